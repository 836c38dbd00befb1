"""The Dagster Definitions: every stage's assets, the main job, the retraining schedule, resources
chosen by deployment (SWEET_PROFILE, SWEET_HOME)."""

from __future__ import annotations

from dagster import AssetSelection, Definitions, RunRequest, ScheduleEvaluationContext, define_asset_job, schedule

from assets.annotations import keyframe_annotations
from assets.arrow_frames import arrow_frames
from assets.closed_loop import closed_loop_eval
from assets.episodes import raw_episodes
from assets.filtered_edits import filter_keeps_true_keyframes, filtered_edits
from assets.mixed_dataset import mixed_dataset
from assets.planner import edited_targets, planner_base, planner_lora, task_state_probe
from assets.predictor import predictor_partitions, trained_predictor
from assets.report import evaluation_report
from assets.video_baseline import video_baseline, video_baseline_model
from resources import SweetConfig, resources_for_deployment
from resources.partitions import task_partitions

DATA_ASSETS = [raw_episodes, keyframe_annotations, arrow_frames, task_state_probe]
ALL_ASSETS = [*DATA_ASSETS, planner_base, planner_lora, video_baseline_model, edited_targets, video_baseline,
              filtered_edits, mixed_dataset, trained_predictor, closed_loop_eval, evaluation_report]
ASSET_CHECKS = [filter_keeps_true_keyframes]

# Per-task stages run per partition; the planner learns from every task at once, so it is one
# unpartitioned run between them. `python -m assets.main` runs the three in order.
main_job = define_asset_job(
    "sweet_main",
    selection=AssetSelection.assets(*DATA_ASSETS),
    partitions_def=task_partitions,
    description="Per-task data stages for one task partition: episodes, keyframes, cues, task-state probe.",
)
planner_job = define_asset_job(
    "sweet_planner", selection=AssetSelection.assets(planner_base, planner_lora, video_baseline_model),
    description="Base editor and planner LoRA, trained on all tasks; then the video baseline (wan-tiny) in the "
    "planner's measured training time.",
)
edits_job = define_asset_job(
    "sweet_edits", selection=AssetSelection.assets(edited_targets, video_baseline, filtered_edits, mixed_dataset),
    partitions_def=task_partitions,
    description="Planner edits, held-out keyframe metrics (planner vs video baseline, seconds per plan), the edit "
    "filter and the predictor's mixed dataset for one task partition.",
)
predictor_job = define_asset_job(
    "sweet_predictor", selection=AssetSelection.assets(trained_predictor), partitions_def=predictor_partitions,
    description="One goal-conditioned predictor for one (task, variant) partition.",
)
evaluation_job = define_asset_job(
    "sweet_evaluation", selection=AssetSelection.assets(closed_loop_eval), partitions_def=task_partitions,
    description="Closed-loop trials (Table 2) for one task partition.",
)
report_job = define_asset_job(
    "sweet_report", selection=AssetSelection.assets(evaluation_report),
    description="The evaluation report (HTML + JSON) over everything the run materialised.",
)


@schedule(job=main_job, cron_schedule="0 3 * * 0", description="Weekly retraining: one run per task partition.")
def weekly_retraining(context: ScheduleEvaluationContext):
    for task in task_partitions.get_partition_keys():
        yield RunRequest(run_key=f"{task}-{context.scheduled_execution_time:%Y%m%d}", partition_key=task)


def with_configuration_versions(assets: list, config: SweetConfig) -> list:
    """Each asset's code version + a hash of exactly the settings it reads (resources.config.ASSET_SETTINGS):
    changing one profile value marks that asset stale (and its downstream once it is rebuilt), nothing else."""
    return [a.map_asset_specs(lambda spec: spec.replace_attributes(
        code_version=f"{spec.code_version}+cfg-{config.settings_hash(spec.key.to_user_string())}")) for a in assets]


def build_definitions(profile: str | None = None, home: str | None = None, assets: list | None = None,
                      overrides: dict | None = None) -> Definitions:
    """``profile`` (default $SWEET_PROFILE or cpu) with ``overrides`` of single settings, store at ``home``."""
    resources = resources_for_deployment(profile, home, overrides)
    return Definitions(
        assets=with_configuration_versions(assets or ALL_ASSETS, resources["sweet_config"]),
        asset_checks=ASSET_CHECKS if assets is None else None,
        jobs=[main_job, planner_job, edits_job, predictor_job, evaluation_job, report_job],
        schedules=[weekly_retraining],
        resources=resources,
    )


defs = build_definitions()
