"""Benchmark: the planner on seen-scene vs unseen-scene held-out episodes (Table 1's two splits), through the
graph's own assets but without the video baseline (whose training budget is the planner's own time).

Materialises, only where missing or stale (a killed run continues): the data stages of every task, the
planner base and LoRA, and each task's ``edited_targets``; then prints, per task and method, SSIM and
task-state error on ``heldout`` and ``unseen`` and the drop.

    SWEET_HOME=/tmp/scene python -m benchmarks.scene_shift [--profile cpu] [--tasks lift,can,square]
"""

from __future__ import annotations

import argparse
import json
import time

from dagster import AssetKey, DagsterInstance

from assets.definitions import build_definitions
from assets.stale import needs_materialisation
from resources import ArtifactStore
from sweet_pipeline.evaluation.report import scene_drops
from sweet_pipeline.tasks import TASK_NAMES


def _run(defs, instance, job_name: str, keys: list[str], partition: str | None) -> float:
    job = defs.resolve_job_def(job_name)
    wanted = needs_materialisation(defs, instance, [AssetKey(k) for k in keys], partition)
    if not wanted:
        return 0.0
    started = time.perf_counter()
    result = job.get_subset(asset_selection=set(wanted)).execute_in_process(instance=instance,
                                                                          partition_key=partition)
    if not result.success:
        raise SystemExit(f"{job_name}[{partition}] failed")
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", default=None, help="configuration profile (default $SWEET_PROFILE or cpu)")
    parser.add_argument("--home", default=None, help="artifact store (default $SWEET_HOME or .sweet)")
    parser.add_argument("--tasks", default=",".join(TASK_NAMES), help="tasks (default: all; the planner trains on "
                        "every task's data, so all must be materialised for it)")
    args = parser.parse_args(argv)
    defs = build_definitions(args.profile, args.home)
    instance = DagsterInstance.get()
    tasks = args.tasks.split(",")
    seconds = {}
    for task in tasks:
        seconds[f"data[{task}]"] = _run(defs, instance, "sweet_main",
                                        ["raw_episodes", "keyframe_annotations", "arrow_frames", "task_state_probe"],
                                        task)
    seconds["planner"] = _run(defs, instance, "sweet_planner", ["planner_base", "planner_lora"], None)
    for task in tasks:
        seconds[f"edits[{task}]"] = _run(defs, instance, "sweet_edits", ["edited_targets"], task)
    store: ArtifactStore = defs.resources["store"]
    rows = []
    for task in tasks:
        for r in json.loads((store.path("edited_targets", task) / "metrics.json").read_text()):
            rows.append({**r, "dataset": task})
    print(json.dumps({"seconds": {k: round(v, 1) for k, v in seconds.items()}, "drops": scene_drops(rows),
                      "n": {f"{r['dataset']} {r['split']}": r["n"] for r in rows}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
