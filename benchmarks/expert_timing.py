"""Benchmark: how long the scripted expert takes per subgoal, against the closed loop's step budgets.

Runs the task's expert (no rendering) from consecutive reset seeds and prints its success rate, the
steps it spends in each subgoal (mean, p90, worst) and per phase, next to the budgets the closed loop
gives (the authors' and the scripted ones). ``--set`` tries other expert fields without editing code;
``--osc-speed`` measures how fast robosuite's OSC_POSE moves the gripper at a full command, the floor
under any demonstrator's pace.

    python -m benchmarks.expert_timing --task can --seeds 40
    python -m benchmarks.expert_timing --task can --seeds 40 --set max_speed=0.6 --set lift_clearance=none
    python -m benchmarks.expert_timing --task can --osc-speed
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from sweet_pipeline.data.schema import EpisodeFormatError
from sweet_pipeline.keyframes.annotate import keyframes_from_phases
from sweet_pipeline.sim import experts
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.sim.rollout import run_expert, warm_up
from sweet_pipeline.tasks import get_task_spec


def _value(text: str):
    return None if text.lower() == "none" else json.loads(text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="can", help="lift, can or square (default can)")
    p.add_argument("--seeds", type=int, default=20, help="reset seeds to run (default 20)")
    p.add_argument("--first-seed", type=int, default=500000, help="first reset seed (default 500000)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an expert field (JSON value, or none), e.g. max_speed=0.6; repeatable")
    p.add_argument("--osc-speed", action="store_true",
                   help="instead: command full +y speed from reset for 40 steps and print the gripper's speed")
    args = p.parse_args()

    spec = get_task_spec(args.task)
    sim = make_env(spec, 64)
    if args.osc_speed:
        obs = warm_up(sim, args.first_seed)
        prev, speeds = np.asarray(obs["robot0_eef_pos"]).copy(), []
        for _ in range(40):
            obs = sim.step(np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
            eef = np.asarray(obs["robot0_eef_pos"])
            speeds.append(float(np.linalg.norm(eef - prev)))
            prev = eef.copy()
        print(json.dumps({"task": args.task, "command": "full +y (5 cm)", "metres_per_step_last_30":
                          [round(min(speeds[10:]), 4), round(max(speeds[10:]), 4)]}))
        return
    overrides = {}
    for item in args.set:
        name, _, text = item.partition("=")
        overrides[name] = _value(text)
    base = experts.EXPERTS[spec.expert]
    known = {f.name for f in dataclasses.fields(base)}
    if set(overrides) - known:
        p.error(f"--set: {sorted(set(overrides) - known)} are not fields of {base.__name__}")
    if overrides:  # a subclass with other defaults, registered for this process only
        experts.EXPERTS[spec.expert] = dataclasses.make_dataclass(
            base.__name__ + "Variant", [(k, object, dataclasses.field(default=v)) for k, v in overrides.items()],
            bases=(base,))
    t0 = time.perf_counter()
    lengths, per_phase, successes, total = [], [], 0, []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        episode, ok = run_expert(sim, seed)
        successes += ok
        total.append(len(episode))
        per_phase.append(np.bincount(episode.phases, minlength=len(spec.phases)))
        try:  # steps of each subgoal k_{m-1} -> k_m, as the closed loop counts them
            lengths.append(np.diff(keyframes_from_phases(spec, episode.phases, "expert", seed)))
        except EpisodeFormatError:  # a phase never reached (a failed run)
            pass
    lengths = np.array(lengths)
    print(json.dumps({
        "task": args.task, "overrides": overrides, "seeds": args.seeds, "successes": successes,
        "steps_per_demo": round(float(np.mean(total)), 1),
        "subgoal_steps_mean": lengths.mean(0).round(1).tolist(),
        "subgoal_steps_p90": np.percentile(lengths, 90, 0).round(1).tolist(),
        "subgoal_steps_max": lengths.max(0).tolist(),
        "budgets_authors": list(spec.subgoal_step_budgets), "budgets_scripted": list(spec.step_budgets(True)),
        "phase_steps_mean": dict(zip(spec.phases, np.mean(per_phase, 0).round(1).tolist())),
        "seconds": round(time.perf_counter() - t0, 1)}, indent=1))


if __name__ == "__main__":
    main()
