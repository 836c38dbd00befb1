"""Benchmark: scripted-expert success rate over N seeds per task, and recording throughput.

    python -m benchmarks.experts --seeds 50 [--tasks lift,can,square] [--render-episodes 3]

Success is robosuite's own check at the end of each demonstration. Throughput: control steps per
second without a camera, and seconds per rendered frame, measured on this machine.
"""

import argparse
import json
import time

import numpy as np

from sweet_pipeline.sim.env import make_env
from sweet_pipeline.sim.rollout import render_episode, run_expert
from sweet_pipeline.tasks import TASK_NAMES, get_task_spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=50, help="seeds per task (default 50)")
    parser.add_argument("--seed-base", type=int, default=1000, help="first seed (default 1000, the training range)")
    parser.add_argument("--tasks", default=",".join(TASK_NAMES), help="comma-separated tasks")
    parser.add_argument("--image-size", type=int, default=128, help="render size for the throughput part")
    parser.add_argument("--render-episodes", type=int, default=3, help="episodes rendered to time frames")
    args = parser.parse_args()
    rows = []
    for task in args.tasks.split(","):
        spec = get_task_spec(task)
        sim = make_env(spec, args.image_size)
        ok, steps, sim_s, render_s, frames, failed = 0, [], 0.0, 0.0, 0, []
        for i, seed in enumerate(range(args.seed_base, args.seed_base + args.seeds)):
            t0 = time.perf_counter()
            episode, success = run_expert(sim, seed)
            sim_s += time.perf_counter() - t0
            ok += success
            steps.append(len(episode))
            if not success:
                failed.append(seed)
            if success and i < args.render_episodes:
                t0 = time.perf_counter()
                render_episode(sim, episode)
                render_s += time.perf_counter() - t0
                frames += len(episode)
        sim.close()
        s_per_frame = render_s / max(frames, 1)
        mean_steps = float(np.mean(steps))
        episode_s = sim_s / args.seeds + mean_steps * s_per_frame
        row = {"task": task, "seeds": args.seeds, "successes": ok, "success_rate": ok / args.seeds,
               "failed_seeds": failed, "mean_steps": round(mean_steps, 1),
               "control_steps_per_s": round(sum(steps) / sim_s, 1), "s_per_frame": round(s_per_frame, 4),
               "episodes_per_minute": round(60 / episode_s, 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| task | successes / seeds | mean steps | control steps/s | s per frame | episodes/min |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['successes']}/{r['seeds']} | {r['mean_steps']} | {r['control_steps_per_s']} | "
              f"{r['s_per_frame']} | {r['episodes_per_minute']} |")


if __name__ == "__main__":
    main()
