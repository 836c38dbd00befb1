"""Benchmark: nearest-demonstration replay, Table 2's do-nothing-smart baseline.

Each trial resets to a seed's initial state, picks the training demonstration (of the store's
``raw_episodes``) whose object started nearest, and replays its actions open loop; success is the env's
own check. No camera is rendered, so a trial costs only its simulation steps.

    SWEET_HOME=/tmp/fresh20/.sweet python -m benchmarks.replay_baseline --task can \\
        --eval-seed-base 1100000 --trials 50 [--with-yaw] [--json out.json]

The seeds are the closed loop's (``eval_seed_base`` + i), so a row compares with the Table 2 cells of the
same block trial for trial.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tqdm import tqdm

from resources import ArtifactStore
from resources.artifacts import EPISODES, load_episodes
from sweet_pipeline.evaluation.replay_baseline import NearestDemoReplay, summarise
from sweet_pipeline.paths import sweet_home
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.tasks import get_task_spec


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="can", help="lift, can or square (default can)")
    p.add_argument("--store", default=None, help="artifact store root (default $SWEET_HOME, else ./.sweet)")
    p.add_argument("--eval-seed-base", type=int, default=1100000, help="first trial seed (default 1100000)")
    p.add_argument("--trials", type=int, default=50, help="trials, seeds eval_seed_base.. (default 50)")
    p.add_argument("--with-yaw", action="store_true", help="nearest by start xy and the object's yaw, not xy only")
    p.add_argument("--json", type=Path, default=None, help="also write the summary and every trial here")
    args = p.parse_args()
    store = ArtifactStore(root=args.store or str(sweet_home()))
    episodes = [e for e in load_episodes(store, args.task, with_images=False) if e.meta.get("split") == "train"]
    replay = NearestDemoReplay(episodes, with_yaw=args.with_yaw, source=str(store.path(EPISODES, args.task)))
    sim = make_env(get_task_spec(args.task), 64)
    t0 = time.perf_counter()
    try:
        results = [replay.run(sim, args.eval_seed_base + i)
                   for i in tqdm(range(args.trials), desc=f"{args.task} nearest-demo replay")]
    finally:
        sim.close()
    summary = {"task": args.task, "train_demos": len(episodes), "eval_seed_base": args.eval_seed_base,
               "with_yaw": args.with_yaw, "seconds": round(time.perf_counter() - t0, 1), **summarise(results)}
    low, high = summary["wilson95"]
    print(f"{args.task}: nearest-demo replay {summary['successes']}/{summary['trials']} "
          f"({100 * summary['success_rate']:.0f} %, Wilson 95 % {100 * low:.1f}-{100 * high:.1f}) from "
          f"{len(episodes)} training demos, mean start distance {summary['mean_start_distance_cm']:.1f} cm, "
          f"{summary['seconds']} s")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
