"""The Dagster Definitions: every stage's assets, the main job, the retraining schedule, resources
chosen by deployment (SWEET_PROFILE, SWEET_HOME)."""

from __future__ import annotations

from dagster import AssetSelection, Definitions, RunRequest, ScheduleEvaluationContext, define_asset_job, schedule

from assets.annotations import keyframe_annotations
from assets.arrow_frames import arrow_frames
from assets.episodes import raw_episodes
from assets.partitions import task_partitions
from resources import resources_for_deployment

ALL_ASSETS = [raw_episodes, keyframe_annotations, arrow_frames]

main_job = define_asset_job(
    "sweet_main",
    selection=AssetSelection.all(),
    partitions_def=task_partitions,
    description="The whole asset graph for one task partition.",
)


@schedule(job=main_job, cron_schedule="0 3 * * 0", description="Weekly retraining: one run per task partition.")
def weekly_retraining(context: ScheduleEvaluationContext):
    for task in task_partitions.get_partition_keys():
        yield RunRequest(run_key=f"{task}-{context.scheduled_execution_time:%Y%m%d}", partition_key=task)


def build_definitions(profile: str | None = None, home: str | None = None, assets: list | None = None) -> Definitions:
    return Definitions(
        assets=assets or ALL_ASSETS,
        jobs=[main_job],
        schedules=[weekly_retraining],
        resources=resources_for_deployment(profile, home),
    )


defs = build_definitions()
