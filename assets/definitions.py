"""The Dagster Definitions: every stage's assets, the main job, the retraining job and schedule, resources
chosen by deployment (SWEET_PROFILE, SWEET_HOME)."""

from __future__ import annotations

import os

from dagster import (
    AssetSelection,
    AutomationCondition,
    AutomationConditionSensorDefinition,
    DefaultSensorStatus,
    Definitions,
    define_asset_job,
)

from assets.annotations import keyframe_annotations
from assets.arrow_frames import arrow_frames
from assets.closed_loop import closed_loop_asset, closed_loop_eval
from assets.counterfactuals import counterfactual_exemplars, counterfactual_frames_show_their_label
from assets.cue_control import cue_controllability
from assets.episodes import raw_episodes
from assets.evaluation_plans import evaluation_plans
from assets.filtered_edits import filter_keeps_true_keyframes, filtered_edits
from assets.mixed_dataset import mixed_dataset
from assets.planner import edited_targets, planner_base, planner_lora, task_state_probe
from assets.predictor import predictor_partitions, trained_predictor
from assets.recordings import imported_recordings, recordings_sensor
from assets.replay_baseline import replay_baseline
from assets.report import evaluation_report
from assets.retraining import RETRAIN_CRON, retraining_job, retraining_schedule
from assets.video_baseline import video_baseline, video_baseline_model
from resources import SweetConfig, resources_for_deployment
from resources.executors import executor_for
from resources.partitions import task_partitions

DATA_ASSETS = [raw_episodes, keyframe_annotations, arrow_frames, task_state_probe, counterfactual_exemplars]
ALL_ASSETS = [imported_recordings, *DATA_ASSETS, planner_base, planner_lora, video_baseline_model, edited_targets,
              cue_controllability, video_baseline, filtered_edits, mixed_dataset, trained_predictor,
              evaluation_plans, replay_baseline, closed_loop_eval, evaluation_report]
ASSET_CHECKS = [filter_keeps_true_keyframes, counterfactual_frames_show_their_label]

# Per-task stages run per partition; the planner learns from every task at once, so it is one
# unpartitioned run between them. `python -m assets.main` runs the three in order.
main_job = define_asset_job(
    "sweet_main",
    selection=AssetSelection.assets(*DATA_ASSETS),
    partitions_def=task_partitions,
    description="Per-task data stages for one task partition: episodes, keyframes, cues, task-state probe, "
    "counterfactual exemplars.",
)
planner_job = define_asset_job(
    "sweet_planner", selection=AssetSelection.assets(planner_base, planner_lora, video_baseline_model),
    description="Base editor and planner LoRA, trained on all tasks; then the video baseline (wan-tiny) in the "
    "planner's measured training time.",
)
edits_job = define_asset_job(
    "sweet_edits", selection=AssetSelection.assets(edited_targets, cue_controllability, video_baseline, filtered_edits,
                                                mixed_dataset),
    partitions_def=task_partitions,
    description="Planner edits, held-out keyframe metrics (planner vs video baseline, seconds per plan), the cue's "
    "controllability, the edit "
    "filter and the predictor's mixed dataset for one task partition.",
)
predictor_job = define_asset_job(
    "sweet_predictor", selection=AssetSelection.assets(trained_predictor), partitions_def=predictor_partitions,
    description="One goal-conditioned predictor for one (task, variant) partition.",
)
evaluation_plans_job = define_asset_job(
    "sweet_evaluation_plans", selection=AssetSelection.assets(evaluation_plans, replay_baseline),
    partitions_def=task_partitions,
    description="The closed loop's shared inputs for one task partition: each seed's ground truth and one-shot "
    "plans; and Table 2's nearest-demo replay baseline on the same seeds.",
)
# partitioned like closed_loop_eval: task x (variant, seed block), the blocks the profile's eval_trials make
evaluation_job = define_asset_job(
    "sweet_evaluation", selection=AssetSelection.assets(closed_loop_eval),
    description="Closed-loop trials (Table 2) of one predictor variant on one seed block of one task.",
)
report_job = define_asset_job(
    "sweet_report", selection=AssetSelection.assets(evaluation_report),
    description="The evaluation report (HTML + JSON) over everything the run materialised.",
)


AUTOMATION_SWITCH = "SWEET_AUTOMATION"  # "on": the automation sensor starts running (else it starts stopped)

# Declarative automation: the episodes refresh on the retraining cron; everything downstream follows its
# inputs (eager: when an input partition gets a new materialisation, or the asset is missing), so new
# episodes -> annotations -> planner -> edits -> predictors -> evaluation -> a new report. Nothing runs
# unless the automation sensor is on (SWEET_AUTOMATION=on, or switch it on in the UI).
# The episodes also follow a new imported recording (the drop-folder sensor's runs); recordings themselves are
# imported by that sensor, not by a condition.
AUTOMATION = {"raw_episodes": (AutomationCondition.on_cron(RETRAIN_CRON) | (
    AutomationCondition.any_deps_updated() & ~AutomationCondition.in_progress()).since_last_handled()).with_label(
    f"on_cron({RETRAIN_CRON}) or a new imported recording")}
NOT_AUTOMATED = ("imported_recordings",)
DOWNSTREAM_AUTOMATION = AutomationCondition.eager()


def automation_switched_on() -> bool:
    return os.environ.get(AUTOMATION_SWITCH, "").lower() in ("1", "on", "true", "yes")


def automation_sensor() -> AutomationConditionSensorDefinition:
    running = automation_switched_on()
    return AutomationConditionSensorDefinition(
        "sweet_automation", target=AssetSelection.all(), minimum_interval_seconds=60,
        default_status=DefaultSensorStatus.RUNNING if running else DefaultSensorStatus.STOPPED,
        description=f"Evaluates the assets' automation conditions (episodes on '{RETRAIN_CRON}', the rest eager "
        f"downstream of new inputs). Stopped unless {AUTOMATION_SWITCH}=on.")


def with_configuration_versions(assets: list, config: SweetConfig) -> list:
    """Each asset's code version + a hash of exactly the settings it reads (resources.config.ASSET_SETTINGS):
    changing one profile value marks that asset stale (and its downstream once it is rebuilt), nothing else."""
    return [a.map_asset_specs(lambda spec: spec.replace_attributes(
        code_version=f"{spec.code_version}+cfg-{config.settings_hash(spec.key.to_user_string())}",
        automation_condition=automation_condition(spec.key.to_user_string(), config)))
        for a in assets]


def automation_condition(asset: str, config: SweetConfig) -> AutomationCondition | None:
    """The asset's automation condition. A profile that keeps the predictor stage to some tasks (the cpu
    profile: Lift) leaves the predictor and closed-loop assets without one: a condition cannot pick
    partitions by a setting, and eager would train Can/Square predictors the profile leaves out; there
    `sweet rebuild --stale` or `make run` rebuilds them after the automated upstream."""
    from resources.partitions import task_partitions as tasks

    if asset in NOT_AUTOMATED:
        return None
    per_predictor_task = ("trained_predictor", "evaluation_plans", "replay_baseline", "closed_loop_eval")
    if asset in per_predictor_task and set(config.predictor_tasks) != set(tasks.get_partition_keys()):
        return None
    return AUTOMATION.get(asset, DOWNSTREAM_AUTOMATION)


def build_definitions(profile: str | None = None, home: str | None = None, assets: list | None = None,
                      overrides: dict | None = None) -> Definitions:
    """``profile`` (default $SWEET_PROFILE or cpu) with ``overrides`` of single settings, store at ``home``."""
    custom = assets
    resources = resources_for_deployment(profile, home, overrides)
    config = resources["sweet_config"]
    # the closed loop's partitions follow the profile's seed blocks
    assets = [closed_loop_asset(config.eval_blocks()) if a is closed_loop_eval else a for a in assets or ALL_ASSETS]
    built: list[Definitions] = []  # the retraining job runs the stage jobs of these very Definitions
    retraining = retraining_job(lambda: built[0])
    built.append(Definitions(
        assets=with_configuration_versions(assets, config),
        asset_checks=ASSET_CHECKS if custom is None else None,
        jobs=[main_job, planner_job, edits_job, predictor_job, evaluation_plans_job, evaluation_job, report_job,
              retraining],
        schedules=[retraining_schedule(retraining)],
        sensors=[automation_sensor(), recordings_sensor(resources["sweet_config"], automation_switched_on())],
        resources=resources,
        executor=executor_for(resources["sweet_config"].executor),
    ))
    return built[0]


defs = build_definitions()
