"""Benchmark: how close the keyframe proposer (gripper transitions + end-effector speed) comes to the
simulator's phase keyframes, on scripted episodes it never saw (no rendering: keyframes need no frames).

    python -m benchmarks.keyframe_proposer --episodes 20 --seed-base 970000

Prints JSON: per task and keyframe, the median and 90th-percentile absolute frame offset, and the
same without the pose (gripper signal only, as for a recording without an end-effector pose).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from sweet_pipeline.keyframes.annotate import keyframes_from_phases
from sweet_pipeline.keyframes.proposer import propose_keyframes
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.sim.rollout import run_expert
from sweet_pipeline.tasks import TASK_NAMES, get_task_spec

FPS = 20  # robosuite control frequency


def measure(task: str, episodes: int, seed_base: int) -> dict:
    spec = get_task_spec(task)
    sim = make_env(spec, 32)
    offsets = {"with_pose": [], "gripper_only": []}
    kept, seed = 0, seed_base
    started = time.perf_counter()
    with tqdm(total=episodes, desc=task) as bar:
        while kept < episodes and seed < seed_base + 3 * episodes:
            episode, ok = run_expert(sim, seed)
            seed += 1
            if not ok:
                continue
            truth = keyframes_from_phases(spec, episode.phases, episode.source, seed)
            for name, ep in (("with_pose", episode), ("gripper_only", replace(episode, eef_pos=None))):
                proposed = propose_keyframes(spec, ep, FPS, episode_id=seed)
                offsets[name].append(np.abs(np.subtract(proposed[1:], truth[1:])))
            kept += 1
            bar.update()
    sim.close()
    out: dict = {"episodes": kept, "seconds": round(time.perf_counter() - started, 1)}
    for name, rows in offsets.items():
        arr = np.asarray(rows)  # (episodes, keyframes)
        out[name] = {
            f"k{m + 1}": {"median": float(np.median(arr[:, m])), "p90": float(np.percentile(arr[:, m], 90)),
                          "text": spec.keyframes[m].text}
            for m in range(arr.shape[1])
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES,
                        help="tasks to measure (default: all)")
    parser.add_argument("--episodes", type=int, default=20, help="successful expert episodes per task (default 20)")
    parser.add_argument("--seed-base", type=int, default=970000,
                        help="first reset seed; a block no training or tuning used (default 970000)")
    args = parser.parse_args(argv)
    print(json.dumps({t: measure(t, args.episodes, args.seed_base) for t in args.tasks}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
