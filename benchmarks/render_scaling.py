"""Benchmark: does episode rendering scale with processes on this machine?

    python -m benchmarks.render_scaling [--task can] [--episodes 3] [--processes 2]

Runs the scripted expert and renders its frames (what `raw_episodes` does per episode) for
``--episodes`` seeds in each of ``--processes`` blocks: first the blocks one after the other in this
process, then the same blocks in that many processes at once. Prints frames and seconds (simulation,
rendering) per block, and the wall time of both ways.
"""

import argparse
import os
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def render_block(task: str, first_seed: int, episodes: int, image_size: int) -> str:
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.sim.rollout import render_episode, run_expert
    from sweet_pipeline.tasks import get_task_spec

    sim = make_env(get_task_spec(task), image_size)
    t0, sim_s, render_s, frames = time.perf_counter(), 0.0, 0.0, 0
    for seed in range(first_seed, first_seed + episodes):
        a = time.perf_counter()
        episode, _ = run_expert(sim, seed, noise_std=0.08)
        b = time.perf_counter()
        render_episode(sim, episode)
        render_s += time.perf_counter() - b
        sim_s += b - a
        frames += len(episode)
    return (f"{task} seeds {first_seed}-{first_seed + episodes - 1}: {frames} frames in "
            f"{time.perf_counter() - t0:.1f} s (simulation {sim_s:.1f} s, rendering {render_s:.1f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="can", help="task to render (default can)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per block (default 3)")
    parser.add_argument("--processes", type=int, default=2, help="blocks, and processes at once (default 2)")
    parser.add_argument("--seed-base", type=int, default=1000, help="first seed (default 1000)")
    parser.add_argument("--image-size", type=int, default=128, help="render size (default 128, the cpu profile's)")
    parser.add_argument("--block", type=int, default=None, help=argparse.SUPPRESS)  # one block, in a child process
    args = parser.parse_args()
    seeds = [args.seed_base + i * args.episodes for i in range(args.processes)]
    if args.block is not None:
        print(render_block(args.task, args.block, args.episodes, args.image_size), flush=True)
        return
    t0 = time.perf_counter()
    for first in seeds:
        print("one after the other:", render_block(args.task, first, args.episodes, args.image_size), flush=True)
    serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    children = [subprocess.Popen([sys.executable, "-m", "benchmarks.render_scaling", "--task", args.task,
                                  "--episodes", str(args.episodes), "--image-size", str(args.image_size),
                                  "--block", str(first)], stdout=subprocess.PIPE, text=True) for first in seeds]
    for child in children:
        print("at once:", child.communicate()[0].strip(), flush=True)
    parallel = time.perf_counter() - t0
    print(f"wall: {serial:.1f} s one after the other, {parallel:.1f} s in {args.processes} processes at once "
          f"(the latter includes each process's start-up)")


if __name__ == "__main__":
    main()
