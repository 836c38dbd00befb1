"""The main job: materialise the whole asset graph for every task partition, in process, into the
instance at $DAGSTER_HOME (so `dagster dev` shows the runs, lineage and metadata afterwards).

    python -m assets.main [--tasks lift,can,square]
"""

import argparse
import sys

from dagster import DagsterInstance, Definitions

from sweet_pipeline.tasks import TASK_NAMES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m assets.main", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(TASK_NAMES),
                        help="comma-separated task partitions of the per-task stages (default: all; the "
                        "planner always trains on every task's materialised data)")
    args = parser.parse_args(argv)
    from assets.definitions import defs

    return 0 if run_pipeline(defs, DagsterInstance.get(), args.tasks.split(",")) else 1


def run_pipeline(defs: Definitions, instance: DagsterInstance, tasks: list[str]) -> bool:
    """Per-task data stages for each task, then the planner (all tasks), then per-task edits."""
    stages = [("sweet_main", tasks), ("sweet_planner", [None]), ("sweet_edits", tasks)]
    for job_name, partitions in stages:
        job = defs.resolve_job_def(job_name)
        for partition in partitions:
            label = f"{job.name}[{partition}]" if partition else job.name
            print(f"== materialising {label}", flush=True)
            result = job.execute_in_process(instance=instance, partition_key=partition)
            if not result.success:
                print(f"run {result.run_id} ({label}) failed", file=sys.stderr)
                return False
            print(f"== {label}: run {result.run_id} succeeded", flush=True)
    return True


if __name__ == "__main__":
    sys.exit(main())
