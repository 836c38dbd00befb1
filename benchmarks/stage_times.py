"""Benchmark: where the main job's time went, read from the Dagster instance's own run records.

    python -m benchmarks.stage_times [--since 2026-12-17T12:00] [--json FILE]

Reads every run of the instance at $DAGSTER_HOME (or only those created at or after ``--since``, UTC) and
prints, as Markdown: each stage's wall time (first run start to last run end of that stage's job, so the
data stage's parallel task partitions count once), then every asset step's seconds by partition (Dagster's
step statistics), then the span from the first run's start to the last run's end. Failed and still-running
runs are listed with their status, not left out.
"""

import argparse
import json
from collections import defaultdict
from datetime import UTC, datetime
from typing import Any

from dagster import DagsterInstance, RunsFilter

from assets.main import STAGES

STAGE_OF_JOB = {job: stage for stage, jobs in STAGES.items() for job in jobs}


def stage_times(instance: DagsterInstance, since: datetime | None = None) -> dict[str, Any]:
    """Runs, per-stage wall seconds and per-step seconds of ``instance``'s runs created at/after ``since``."""
    records = instance.get_run_records(filters=RunsFilter(created_after=since) if since else None)
    runs, steps = [], []
    for record in sorted(records, key=lambda r: r.start_time or r.create_timestamp.timestamp()):
        run = record.dagster_run
        start, end = record.start_time, record.end_time
        runs.append({"run_id": run.run_id, "job": run.job_name, "stage": STAGE_OF_JOB.get(run.job_name, run.job_name),
                     "partition": run.tags.get("dagster/partition"), "status": run.status.value,
                     "start": start, "end": end, "seconds": (end - start) if start and end else None})
        for stat in instance.get_run_step_stats(run.run_id):
            if stat.start_time and stat.end_time:
                steps.append({"stage": runs[-1]["stage"], "step": stat.step_key, "partition": runs[-1]["partition"],
                              "status": stat.status.value if stat.status else None,
                              "seconds": stat.end_time - stat.start_time})
    by_stage: dict[str, list[float]] = defaultdict(lambda: [float("inf"), 0.0])
    for run in runs:
        if run["start"] and run["end"]:
            span = by_stage[run["stage"]]
            span[0], span[1] = min(span[0], run["start"]), max(span[1], run["end"])
    starts = [r["start"] for r in runs if r["start"]]
    ends = [r["end"] for r in runs if r["end"]]
    return {"runs": runs, "steps": steps,
            "stages": {stage: end - start for stage, (start, end) in by_stage.items()},
            "span_seconds": (max(ends) - min(starts)) if starts and ends else None}


def _minutes(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds / 60:.1f} min ({seconds:.0f} s)"


def _cell(partition: str | None) -> str:
    # multi-partition keys ("lift|mix") hold the table's own separator: escaped, they stay one cell
    return (partition or "-").replace("|", "\\|")


def markdown(times: dict[str, Any]) -> str:
    lines = ["| stage | wall (first start to last end) |", "|---|---|"]
    order = [s for s in STAGES if s in times["stages"]] + [s for s in times["stages"] if s not in STAGES]
    lines += [f"| {stage} | {_minutes(times['stages'][stage])} |" for stage in order]
    lines += ["", "| stage | step | partition | seconds |", "|---|---|---|---|"]
    lines += [f"| {s['stage']} | {s['step']} | {_cell(s['partition'])} | {s['seconds']:.0f} |" for s in times["steps"]]
    unfinished = [r for r in times["runs"] if r["status"] != "SUCCESS"]
    if unfinished:
        lines += ["", "Runs that did not succeed:"]
        lines += [f"- {r['job']}[{r['partition'] or '-'}] {r['run_id']}: {r['status']}" for r in unfinished]
    lines += ["", f"First run start to last run end: {_minutes(times['span_seconds'])}, {len(times['runs'])} runs."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.stage_times", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--since", help="only runs created at or after this UTC time (ISO 8601, e.g. 2026-12-17T12:00)")
    p.add_argument("--json", help="also write the runs, steps and stage times to this JSON file")
    args = p.parse_args(argv)
    since = datetime.fromisoformat(args.since).replace(tzinfo=UTC) if args.since else None
    times = stage_times(DagsterInstance.get(), since)
    print(markdown(times))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(times, f, indent=1)


if __name__ == "__main__":
    main()
