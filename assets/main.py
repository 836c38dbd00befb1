"""The main job: materialise the whole asset graph for every task partition, in process, into the
instance at $DAGSTER_HOME (so `dagster dev` shows the runs, lineage and metadata afterwards).

    python -m assets.main [--tasks lift,can,square]
"""

import argparse
import sys

from dagster import DagsterInstance

from sweet_pipeline.tasks import TASK_NAMES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m assets.main", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(TASK_NAMES),
                        help="comma-separated task partitions to materialise (default: all)")
    args = parser.parse_args(argv)
    from assets.definitions import defs, main_job

    instance = DagsterInstance.get()
    job = defs.get_job_def(main_job.name)
    for task in args.tasks.split(","):
        print(f"== materialising the asset graph for task partition {task!r}", flush=True)
        result = job.execute_in_process(instance=instance, partition_key=task)
        if not result.success:
            print(f"run {result.run_id} for {task} failed", file=sys.stderr)
            return 1
        print(f"== {task}: run {result.run_id} succeeded", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
