"""Scheduled retraining: one run that refreshes the episodes, then rebuilds every stage that the refresh
(new recordings, a new scripted draw) or a code or configuration change since the last run made stale,
stage by stage, down to a new report: planner, video baseline, edits, predictors, closed loop, report.

The stages are partitioned differently (per task, all tasks, per task x variant), so one Dagster run cannot
hold them all; this run launches the same per-stage runs `make run` does (assets.main.run_pipeline), each
tagged with this run's id, on this run's instance, in dependency order. With the automation sensor on, the
episodes' on_cron condition and the eager conditions downstream do the same without this job."""

from collections.abc import Callable

from dagster import (
    Config,
    Definitions,
    Failure,
    JobDefinition,
    OpExecutionContext,
    RunRequest,
    ScheduleDefinition,
    ScheduleEvaluationContext,
    job,
    op,
    schedule,
)
from pydantic import Field

from sweet_pipeline.tasks import TASK_NAMES

RETRAIN_CRON = "0 3 * * 0"  # Sundays 03:00 UTC
RETRAINING_JOB = "sweet_retraining"
RETRAINING_RUN_TAG = "sweet/retraining_run"  # on every stage run a retraining run launched


class RetrainingConfig(Config):
    tasks: list[str] = Field(default_factory=lambda: list(TASK_NAMES),
                             description="task partitions of the per-task stages (the planner trains on all)")
    refresh_data: bool = Field(default=True, description="re-materialise the episodes first (scripted experts "
                               "re-drawn, recordings re-read); off: rebuild only what is stale now")
    retrain: bool = Field(default=False, description="retrain and re-evaluate every stage after the data even "
                          "when nothing upstream changed (e.g. to measure another training draw)")


def retraining_job(definitions: Callable[[], Definitions]) -> JobDefinition:
    """The retraining job over the Definitions ``definitions()`` returns (the code location's own, resolved
    when the run starts, so the job sees the same assets, profile and store as every other job)."""
    from assets.main import STAGES, run_pipeline

    @op(description="Refresh the episodes, then rebuild every stale stage down to the report, one Dagster run "
        "per stage and partition, each tagged with this run's id.")
    def rebuild_stale_stages(context: OpExecutionContext, config: RetrainingConfig) -> None:
        defs = definitions()
        tags = {RETRAINING_RUN_TAG: context.run_id}
        # the data stage rebuilds what is stale either way; refresh_data forces it, retrain the rest
        for stages, force in ((["data"], config.refresh_data), ([s for s in STAGES if s != "data"], config.retrain)):
            context.log.info(f"stages {', '.join(stages)} for {', '.join(config.tasks)}"
                             f"{' (all rebuilt)' if force else ' (stale partitions only)'}")
            if not run_pipeline(defs, context.instance, config.tasks, stages=stages, force=force, tags=tags,
                                log=context.log.info):
                raise Failure(f"a stage run failed (stages {stages}); its run log (tag {RETRAINING_RUN_TAG}="
                              f"{context.run_id}) holds the error")

    @job(name=RETRAINING_JOB, tags={"sweet/kind": "retraining"},
         description="Weekly retraining: refresh the episodes, then the planner, video baseline, edits, predictors, "
         "closed loop and report wherever they are stale (configuration, code or input data changed).")
    def sweet_retraining():
        rebuild_stale_stages()

    return sweet_retraining


def retraining_schedule(retraining: JobDefinition) -> ScheduleDefinition:
    @schedule(job=retraining, cron_schedule=RETRAIN_CRON, name="weekly_retraining",
              description="Weekly retraining run: new episodes, then every stale stage down to a new report.")
    def weekly_retraining(context: ScheduleEvaluationContext):
        return RunRequest(run_key=f"retraining-{context.scheduled_execution_time:%Y%m%d}")

    return weekly_retraining
