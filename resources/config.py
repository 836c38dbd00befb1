"""Pipeline configuration as a Dagster resource, one profile per deployment."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tomllib
import types
import typing
from importlib import resources as importlib_resources
from typing import Any, Literal, get_type_hints

from dagster import Config, ConfigurableResource
from pydantic import Field, ValidationError, create_model, model_validator

from sweet_pipeline.evaluation.edit_filter import FilterThresholds
from sweet_pipeline.predictor.configuration_goal_diffusion import PredictorSettings, PredictorTrainConfig

DEFAULT_PROFILE = "cpu"
# Reset seeds: training episodes start at seed_base; evaluation draws from HELD_OUT_SEED_BASE on,
# a range no profile's training seeds reach, so held-out trials never reuse a training scene.
HELD_OUT_SEED_BASE = 900_000
# unseen-scene test episodes (rendered in a scene variant never trained on) start here
UNSEEN_SEED_BASE = HELD_OUT_SEED_BASE + 5_000


def library_section(cls: type, what: str) -> type[Config]:
    """A Dagster ``Config`` class whose fields are exactly those of the library dataclass ``cls``: the same
    names, defaults, descriptions and bounds (declared once, with ``sweet_pipeline.settings.setting``).
    ``build()`` returns the library object; building it validates the values where ``cls`` defines them,
    so a bad value fails when the profile loads, naming the section and the field."""
    hints = get_type_hints(cls)
    spec: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        kind, default = hints[f.name], f.default
        if f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if typing.get_origin(kind) is tuple:  # Dagster's config types have lists, not tuples
            kind, default = list[typing.get_args(kind)[0]], list(default)
        if kind is dict:
            kind = dict[str, Any]
        meta = f.metadata
        spec[f.name] = (kind, Field(default=default, description=meta.get("help") or None))

    def build(self):
        return cls(**self.model_dump())

    def check(self):
        try:
            self.build()
        except (TypeError, ValueError) as err:
            raise ValueError(str(err)) from None
        return self

    section = create_model(f"{cls.__name__}Section", __base__=Config, __doc__=f"{what} (fields of {cls.__module__}."
                           f"{cls.__name__})", __validators__={"check": model_validator(mode="after")(check)},
                           **spec)
    section.build = build
    section.library_class = cls
    return section


PredictorSection = library_section(PredictorSettings, "the predictor's architecture and sampler")
PredictorTrainingSection = library_section(PredictorTrainConfig, "how the predictor trains")
EditFilterSection = library_section(FilterThresholds, "the edit filter's thresholds")
# configuration sections (tables in profiles.toml) and the library class behind each
SECTIONS = {"predictor": PredictorSection, "predictor_training": PredictorTrainingSection,
            "edit_filter": EditFilterSection}
# flat names of earlier versions -> where the setting lives now (named in the unknown-setting error)
RENAMED = {
    **{f"filter_{n}": f"edit_filter.{n}" for n in ("background_psnr_min", "object_match_min", "robot_region_mse_max",
                                                  "robot_region_ratio_max", "require_gripper_state")},
    "filter_gripper_max": "edit_filter.gripper_px_max", "filter_object_max": "edit_filter.object_px_max",
    **{f"predictor_{n}": f"predictor.{n}" for n in ("image_size", "crop_ratio", "down_dims", "goal_resolution",
                                                   "n_obs_steps", "prediction_type")},
    "predictor_sampler": "predictor.inference_sampler", "predictor_inference_steps": "predictor.num_inference_steps",
    **{f"predictor_{n}": f"predictor_training.{n}" for n in ("steps", "batch_size", "lr", "seed", "ema_power")},
}


class SweetConfig(ConfigurableResource):
    """Sizes and seeds of one run. Every task constant lives in the task specs, not here."""

    profile: str = Field(default=DEFAULT_PROFILE, description="profile name (tiny, cpu, cpu-full, paper)")
    episodes_per_task: int = Field(ge=1, description="successful scripted demonstrations to keep per task")
    task_episodes: dict[str, int] = Field(default={}, description="per-task override of episodes_per_task "
                                          "(e.g. more Lift demonstrations for the predictor)")
    image_size: int = Field(ge=32, le=1024, description="agentview side in pixels (square), stored in the dataset")
    heldout_per_task: int = Field(ge=0, default=0,
                                  description="extra episodes from held-out seeds, for evaluation only")
    seed_base: int = Field(ge=0, default=1000, description="first reset seed of the training episodes")
    max_attempts_factor: float = Field(ge=1, default=1.5, description="give up after this many x episodes attempts")
    expert_noise: float = Field(ge=0, le=1, default=0.08,
                                description="std of Gaussian noise on the expert's position action")
    device: Literal["cpu", "cuda"] = Field(default="cpu", description="where every model trains and runs: cpu or cuda")
    planner_backend: str = Field(default="kontext-tiny", description="planner backend, by registered name "
                                 "(sweet_pipeline.backends.PLANNER_BACKENDS: kontext-tiny, flux-kontext)")
    planner_options: dict[str, Any] = Field(default={}, description="the planner backend's own configuration "
                                            "fields (its configuration dataclass, e.g. FluxKontextConfig: "
                                            "model_path, dtype, lora_rank, steps ...), passed through unchanged")
    planner_counterfactual_exemplars: int = Field(ge=0, default=0, description="per task: training transitions "
                                                  "re-simulated with the arm sent to a displaced end point, "
                                                  "ending in the other gripper state, and added to the planner's "
                                                  "exemplar bank (not its training), so a cue drawn in the other "
                                                  "colour finds an exemplar in that state; 0 = none (more than "
                                                  "the task has transitions: several samples of each)")
    planner_displaced_exemplars: dict[str, int] = Field(default={}, description="per task (e.g. {can = 144}): "
                                                        "training transitions re-simulated with the arm sent 2-28 px "
                                                        "(at 128 px) off the true end, ending in the demonstration's "
                                                        "own gripper state, added to the planner's exemplar bank (not "
                                                        "its training): they fill the workspace between the "
                                                        "demonstrations' ends, so a cue pointing elsewhere finds an "
                                                        "exemplar whose gripper ends near it; a task not named: none")
    planner_lora_options: dict[str, Any] = Field(default={}, description="the planner backend's options that only "
                                                 "the LoRA stage reads, so changing one retrains the LoRA and not "
                                                 "the base editor (kontext-tiny: anchor_on_init; flux-kontext: "
                                                 "none)")
    planner_image_size: int = Field(ge=16, le=2048, default=128,
                                    description="side the planner edits at (frames are resized)")
    planner_base_steps: int = Field(ge=0, default=700, description="base editor training steps (frame pairs)")
    planner_lora_steps: int = Field(ge=1, default=250, description="planner LoRA steps (keyframe transitions)")
    planner_batch_size: int = Field(ge=1, default=16, description="editor training batch size")
    planner_lr: float = Field(gt=0, le=1, default=1e-3, description="editor learning rate (base); LoRA uses lora_lr")
    lora_lr: float = Field(gt=0, le=1, default=1e-3, description="LoRA learning rate")
    arrow_dropout: float = Field(ge=0, le=1, default=0.5, description="probability of training an edit without its cue")
    planner_inference_steps: int = Field(ge=1, le=1000, default=8, description="flow-matching Euler steps per edit")
    planner_seed: int = Field(ge=0, default=0, description="seed of training batches and of sampling noise")
    planner_retrieval_strength: float = Field(ge=0, le=1, default=0.3,
                                              description="kontext-tiny: start each edit from the "
                                              "nearest same-prompt training keyframe noised to this flow time "
                                              "(SDEdit) instead of pure noise; 0 = from noise (the paper's). "
                                              "Stored with the LoRA with its exemplar bank (docs/BENCHMARKS.md)")
    planner_cue_retrieval_px: float = Field(ge=0, le=2048, default=0.0, description="kontext-tiny: cue-aware "
                                            "retrieval: only exemplars whose gripper ends within this many "
                                            "pixels (at planner_image_size) of the closest one to the cue's end "
                                            "point compete, the nearest frame among them wins, so the plan goes "
                                            "where the cue points; 0 = retrieval by the frame only. Stored with "
                                            "the LoRA (docs/BENCHMARKS.md)")
    planner_retrieval_fraction: float = Field(ge=0, le=1, default=0.0, description="kontext-tiny: fraction of "
                                              "LoRA training samples that start on the retrieval path, from the "
                                              "other-episode keyframe retrieval would pick (cue-aware at "
                                              "planner_cue_retrieval_px) noised below the retrieval strength; 0 = "
                                              "every sample from its own noised target (docs/BENCHMARKS.md)")
    planner_keep_gripper_px: float = Field(ge=0, le=512, default=0.0, description="kontext-tiny with cue-aware "
                                           "retrieval: keep the retrieved keyframe's pixels in a square this wide "
                                           "(px at planner_image_size) around the cue's end point (or the "
                                           "retrieved exemplar's gripper: planner_keep_window_on), feathered, "
                                           "because the edit puts the fingers back in the state the subtask's text "
                                           "usually ends in while the keyframe retrieved for the cue's colour shows "
                                           "that colour; changes no weight, travels with the LoRA; 0 = off "
                                           "(docs/BENCHMARKS.md, thirty-second session)")
    planner_keep_window_on: Literal["cue", "retrieved"] = Field(default="cue", description="where the kept "
                                                              "window (planner_keep_gripper_px) is centred: on the "
                                                              "cue's end point, or on the retrieved exemplar's own "
                                                              "recorded gripper end, which may lie a few pixels "
                                                              "from the cue's end; travels with the LoRA "
                                                              "(docs/BENCHMARKS.md, thirty-sixth session)")
    probe_steps: int = Field(ge=1, default=1200, description="task-state probe training steps (batch 32)")
    probe_finger_pairs: int = Field(ge=0, default=512, description="training frames of a task, spread over its "
                                    "training episodes, the task-state probe also sees re-rendered with the fingers "
                                    "in the other state (sweet_pipeline.sim.finger_swaps; a quarter of each batch, "
                                    "as whole pairs): on real frames the context gives the state away, on these "
                                    "only the fingers do; 0 = none. An eighth as many held-out frames score it "
                                    "(docs/BENCHMARKS.md)")
    probe_finger_crop_px: int = Field(ge=0, le=512, multiple_of=4, default=32, description="side in pixels (of an "
                                      "image_size frame) of the crop around the gripper the task-state probe's "
                                      "finger reader reads open/closed from, at full resolution; edits and "
                                      "keyframes are scored by it. 0 = no finger reader: open/closed from the "
                                      "probe's 80 px context readout, which read Can's true keyframes at 0.58 "
                                      "(docs/BENCHMARKS.md)")
    probe_finger_steps: int = Field(ge=1, default=3000, description="finger reader training steps (64 crops each)")
    probe_input_size: int = Field(ge=16, le=2048, default=80, description="side in pixels the task-state probe "
                                  "downsamples larger frames to before reading them (positions are still "
                                  "reported at image_size); at 80 px its 1,200 steps cost about what 600 cost at "
                                  "128 px and read open/closed far better (docs/BENCHMARKS.md)")
    torch_threads: int = Field(ge=1, le=256, default=2, description="torch CPU threads for training")
    lpips_weights: str | None = Field(default=None, description="AlexNet state dict for LPIPS; absent = LPIPS "
                                      "reported unavailable")
    edited_goal_sources: list[str] = Field(default=["single_step", "plan"], description="which planner outputs "
                                           "are candidate edited goals: single_step (the edit of the real source "
                                           "keyframe, the paper's) and/or plan (the keyframe of the successive plan "
                                           "from the episode's first frame, what the predictor sees at run time)")
    edit_filter: EditFilterSection = Field(default=EditFilterSection(), description=EditFilterSection.__doc__)
    predictor: PredictorSection = Field(default=PredictorSection(), description=PredictorSection.__doc__)
    predictor_training: PredictorTrainingSection = Field(default=PredictorTrainingSection(),
                                                         description=PredictorTrainingSection.__doc__)
    task_predictor: dict[str, dict[str, Any]] = Field(
        default={}, description="per-task overrides of the predictor section, field by field, e.g. can = "
        "{ image_size = 128 } (Can's grasp needs finer depth than Lift's)")
    task_predictor_training: dict[str, dict[str, Any]] = Field(
        default={}, description="per-task overrides of the predictor_training section, e.g. can = { steps = 2500 }")
    chunk_stride: int = Field(ge=1, default=8, description="window stride of training chunks inside keyframe intervals")
    predictor_tasks: list[str] = Field(default=["lift"], description="tasks the predictor stage (training and "
                                       "closed-loop evaluation) runs on")
    predictor_snapshot_steps: list[int] = Field(default=[], description="training steps at which an intermediate "
                                                "policy is kept, for the success-vs-training-step curve")
    predictor_snapshot_variants: list[str] = Field(default=["mix"], description="variants that keep snapshots")
    eval_curve_trials: int = Field(ge=0, default=10, description="seeds per snapshot for the success-vs-step curve "
                                   "(Mix-trained, generated targets); 0 = no curve")
    eval_seed_base: int = Field(ge=0, default=HELD_OUT_SEED_BASE + 10_000, description="first reset seed of the "
                                "closed-loop trials (held out from every training split and from the planner's "
                                "held-out episodes); move it to a fresh block to report on seeds nothing was "
                                "tuned on")
    eval_trials: int = Field(ge=0, default=50, description="closed-loop trials per (variant, target) cell")
    eval_block_trials: int = Field(ge=0, default=25, description="seeds per seed block: the closed loop is "
                                   "partitioned by task x (variant, block), so blocks run as separate steps an "
                                   "executor can spread, and more trials add blocks instead of redoing them; 0 = one "
                                   "block of every trial")
    eval_workers: int = Field(ge=1, le=256, default=2, description="parallel trial processes (one per core)")
    data_workers: int = Field(ge=1, le=64, default=1, description="task partitions whose data stage `make run` "
                              "runs at once, each in its own process (rendering uses about one core a process; "
                              "the sweet_simulation pool's limit must allow as many)")
    train_workers: int = Field(ge=1, le=64, default=1, description="predictor partitions `make run` trains at "
                               "once, each in its own process at torch_threads // train_workers threads (two "
                               "trainings at one thread each did ~1.4x the work of one at two on 2 cores)")
    eval_videos: int = Field(ge=0, default=2, description="trials per cell that write an MP4")
    eval_feedback: bool = Field(default=True, description="also run the Mix predictor with feedback replanning")
    eval_scene_cues: bool = Field(default=True, description="also run the Mix predictor on generated targets planned "
                                  "with cues computed from the scene's poses instead of the seed's expert path (what "
                                  "a user without an expert has)")
    video_backend: str = Field(default="wan-tiny", description="video baseline backend, by registered name "
                               "(sweet_pipeline.backends.VIDEO_BACKENDS: wan-tiny, wan2.2-ti2v)")
    video_options: dict[str, Any] = Field(default={}, description="the video backend's own configuration fields "
                                          "(e.g. WanTI2VConfig: model_path, dtype, lora_rank ...)")
    video_clip_frames: int = Field(ge=2, default=5, description="frames per generated clip, condition frame included; "
                                   "the last is the keyframe")
    video_budget_seconds: float | None = Field(default=None, description="wan-tiny training wall-clock budget; "
                                               "unset = the planner's measured base + LoRA training seconds "
                                               "(the paper's controlled comparison)")
    video_max_steps: int = Field(ge=1, default=100_000, description="cap on wan-tiny training steps (the budget "
                                 "normally ends training first)")
    video_batch_size: int = Field(ge=1, default=16, description="wan-tiny training batch size (clips)")
    video_latency_plans: int = Field(ge=1, default=4,
                                     description="held-out plans timed per method for seconds per plan")
    unseen_per_task: int = Field(ge=0, le=10_000, default=0, description="extra test episodes per task from "
                                 "seeds of their own, rendered in unseen_scene (never trained on): Table 1's "
                                 "unseen-scene rows")
    unseen_scene: str = Field(default="unseen-tinted", description="scene variant of the unseen-scene episodes "
                              "(sweet_pipeline.sim.env.SCENES: material tints and light scale)")
    episode_sources: dict[str, dict[str, Any]] = Field(
        default={}, description="per-task episode source (sweet_pipeline.data.sources): kind scripted (default), "
        "robomimic, lerobot, mcap or dataset (a `sweet import` output), with its path, heldout count, "
        "unseen_scenes and the kind's own keys")
    drop_folder: str | None = Field(default=None, description="folder watched by the recordings sensor: each new "
                                    "or changed robomimic HDF5, LeRobot directory or MCAP log becomes a partition "
                                    "of imported_recordings")
    drop_interval_seconds: int = Field(ge=5, le=86_400, default=60, description="the sensor's minimum interval")
    drop_import: dict[str, Any] = Field(default={}, description="how dropped LeRobot / MCAP recordings are read: "
                                        "task (required for them) and the source keys of their kind (preset, "
                                        "image_topic, gripper_topic, ...); robomimic files name their task")
    executor: dict[str, Any] = Field(
        default={"kind": "multiprocess"}, description="how launched runs (dagster dev, the schedule, sensors, "
        "backfills) execute their steps: kind multiprocess (default), dask or k8s, with that executor's own "
        "configuration (resources/executors.py); `make run` executes in process and ignores it")
    annotations_dir: str | None = Field(
        default=None, description="folder with human annotation files <task>.json (sweet-annotations/1); "
        "when a task's file exists it replaces the phase-derived keyframes")

    def source_for(self, task: str):
        """The task's validated episode source (scripted when the profile names none)."""
        from sweet_pipeline.data.sources import SourceSpec

        return SourceSpec.from_config(task, self.episode_sources.get(task))

    def predictor_for(self, task: str):
        """The task's ``PredictorSettings``: the predictor section with ``task_predictor[task]`` over it."""
        return _with_overrides(self.predictor, self.task_predictor, task, "task_predictor")

    def predictor_training_for(self, task: str):
        """The task's ``PredictorTrainConfig``: predictor_training with ``task_predictor_training[task]``."""
        return _with_overrides(self.predictor_training, self.task_predictor_training, task, "task_predictor_training")

    def eval_blocks(self) -> int:
        """Seed blocks of the closed loop (its partitions per task and variant): eval_trials in blocks of
        eval_block_trials, the last one shorter; at least one."""
        if not self.eval_block_trials:
            return 1
        return max(1, -(-self.eval_trials // self.eval_block_trials))

    def block_slice(self, block: int) -> slice:
        """The positions in the evaluation's seed list that seed block ``block`` holds."""
        if not self.eval_block_trials:
            return slice(0, self.eval_trials)
        return slice(block * self.eval_block_trials, min(self.eval_trials, (block + 1) * self.eval_block_trials))

    def episodes_for(self, task: str) -> int:
        """Training demonstrations kept for ``task``."""
        return self.task_episodes.get(task, self.episodes_per_task)

    # --- the library's configuration objects, built from these fields in one place -------------------
    def planner_backend_settings(self, lora: bool = False):
        """The planner backend's settings; ``lora``: with the LoRA-only options (what planner_lora reads)."""
        from sweet_pipeline.backends import BackendSettings

        return BackendSettings(image_size=self.planner_image_size, inference_steps=self.planner_inference_steps,
                               device=self.device, options=dict(self.planner_options),
                               lora_options=dict(self.planner_lora_options) if lora else {})

    def video_backend_settings(self):
        from sweet_pipeline.backends import BackendSettings

        return BackendSettings(image_size=self.planner_image_size, inference_steps=self.planner_inference_steps,
                               device=self.device, clip_frames=self.video_clip_frames,
                               options=dict(self.video_options))

    # --- which asset reads what: the configuration part of each asset's version ----------------------
    def reads(self, asset: str) -> SettingsView:
        """This configuration as ``asset`` may see it: only the fields ``ASSET_SETTINGS`` declares for it,
        so an undeclared read (one its version would not follow) fails loudly instead of going unnoticed."""
        return SettingsView(self, asset)

    def settings_hash(self, asset: str) -> str:
        """Hash of exactly the settings ``asset`` reads; folded into its code version, so changing one
        profile value marks that asset (and, through data versions, its downstream) stale, nothing else."""
        values = {name: getattr(self, name) for name in settings_of(asset)}
        return hashlib.sha1(json.dumps(values, sort_keys=True, default=str).encode()).hexdigest()[:10]


# Settings each asset reads. Operational settings that do not change an artifact (torch_threads,
# eval_workers: trials are seeded per seed whatever the worker count) are readable by every asset and
# stay out of the versions.
OPERATIONAL = ("profile", "torch_threads", "eval_workers", "data_workers", "train_workers", "executor")
PLANNER_MODEL = ("device", "planner_backend", "planner_options", "planner_image_size", "planner_inference_steps")
ASSET_SETTINGS: dict[str, tuple[str, ...]] = {
    "raw_episodes": ("episodes_per_task", "task_episodes", "heldout_per_task", "image_size", "seed_base",
                     "max_attempts_factor", "expert_noise", "episode_sources", "unseen_per_task", "unseen_scene"),
    "keyframe_annotations": ("annotations_dir",),
    "imported_recordings": ("image_size", "drop_folder", "drop_import"),
    "arrow_frames": (),
    "task_state_probe": ("probe_steps", "probe_input_size", "probe_finger_pairs", "probe_finger_crop_px",
                         "probe_finger_steps"),
    "counterfactual_exemplars": ("planner_counterfactual_exemplars", "planner_displaced_exemplars", "planner_seed"),
    "planner_base": (*PLANNER_MODEL, "arrow_dropout", "planner_base_steps", "planner_batch_size", "planner_lr",
                     "planner_seed"),
    "planner_lora": (*PLANNER_MODEL, "arrow_dropout", "planner_lora_steps", "planner_batch_size", "lora_lr",
                     "planner_seed", "planner_retrieval_strength", "planner_cue_retrieval_px",
                     "planner_retrieval_fraction", "planner_lora_options", "planner_keep_gripper_px",
                     "planner_keep_window_on"),
    "video_baseline_model": ("device", "video_backend", "video_options", "planner_image_size",
                             "planner_inference_steps", "video_clip_frames", "arrow_dropout", "video_max_steps",
                             "video_batch_size", "planner_lr", "planner_seed", "video_budget_seconds"),
    "edited_targets": ("device", "planner_seed", "lpips_weights"),
    "cue_controllability": ("device", "planner_seed"),
    "video_baseline": ("device", "planner_seed", "lpips_weights", "video_latency_plans"),
    "filtered_edits": ("edit_filter",),
    # the predictor settings for wrist_camera and image_size: the eye-in-hand frames it renders
    "mixed_dataset": ("chunk_stride", "edited_goal_sources", "predictor", "task_predictor"),
    "trained_predictor": ("device", "predictor", "predictor_training", "task_predictor", "task_predictor_training",
                          "predictor_snapshot_steps", "predictor_snapshot_variants"),
    "evaluation_plans": ("device", "image_size", "expert_noise", "eval_seed_base", "eval_trials", "eval_scene_cues",
                         "episode_sources"),
    "closed_loop_eval": ("device", "image_size", "expert_noise", "eval_seed_base", "eval_trials", "eval_block_trials",
                         "eval_videos", "eval_feedback", "eval_scene_cues", "eval_curve_trials", "predictor_training",
                         "task_predictor_training", "episode_sources"),
    "replay_baseline": ("eval_seed_base", "eval_trials", "episode_sources"),
    "evaluation_report": ("predictor_tasks", "eval_trials", "eval_block_trials"),
}


def settings_of(asset: str) -> tuple[str, ...]:
    if asset not in ASSET_SETTINGS:
        raise KeyError(f"asset {asset!r} declares no settings in resources.config.ASSET_SETTINGS")
    return ASSET_SETTINGS[asset]


def _with_overrides(section, overrides: dict[str, dict[str, Any]], task: str, name: str):
    cls = section.library_class
    values = {**section.model_dump(), **overrides.get(task, {})}
    unknown = sorted(set(overrides.get(task, {})) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{name}.{task}: unknown field(s) {unknown} (fields of {cls.__name__})")
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}.{task}: {err}") from None


class SettingsView:
    """Read-only view of a ``SweetConfig`` limited to one asset's declared settings (and its methods,
    which read through the view, so they are checked too)."""

    def __init__(self, config: SweetConfig, asset: str) -> None:
        object.__setattr__(self, "_config", config)
        object.__setattr__(self, "_asset", asset)
        object.__setattr__(self, "_allowed", frozenset(settings_of(asset)) | frozenset(OPERATIONAL))

    def __getattr__(self, name: str):
        config = object.__getattribute__(self, "_config")
        method = getattr(type(config), name, None)
        if callable(method) and not name.startswith("_"):
            return types.MethodType(method, self)
        if name in type(config).model_fields:
            if name not in object.__getattribute__(self, "_allowed"):
                raise AttributeError(f"asset {self._asset!r} reads setting {name!r} without declaring it in "
                                     "resources.config.ASSET_SETTINGS (its version would not follow the setting)")
            return getattr(config, name)
        return getattr(config, name)

    def __setattr__(self, name: str, value) -> None:
        raise AttributeError("configuration is read-only")


def load_profile(name: str | None = None, overrides: dict[str, Any] | None = None) -> SweetConfig:
    """A profile of ``profiles.toml`` (default $SWEET_PROFILE or cpu), with ``overrides`` on top."""
    name = name or os.environ.get("SWEET_PROFILE", DEFAULT_PROFILE)
    profiles = tomllib.loads(importlib_resources.files(__package__).joinpath("profiles.toml").read_text())
    values = profile_values(profiles, name)
    if os.environ.get("SWEET_TORCH_THREADS"):
        # per-process override, e.g. two 1-thread trainings side by side on 2 cores
        values["torch_threads"] = int(os.environ["SWEET_TORCH_THREADS"])
    if os.environ.get("SWEET_CONFIG"):
        # a user's file of settings over the profile (weight paths, a fresh evaluation seed block, ...)
        path = os.environ["SWEET_CONFIG"]
        try:
            values = merge_settings(values, tomllib.loads(open(path).read()))
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"SWEET_CONFIG={path}: cannot read it as TOML ({err})") from err
    values = merge_settings(values, overrides or {})
    check_names(values, name)
    try:
        config = SweetConfig(profile=name, **values)
    except ValidationError as err:
        problems = "; ".join(_problem(e) for e in err.errors())
        raise ValueError(f"{_where(name)}: {problems}") from None
    check_sources(config, name)
    from sweet_pipeline.sim.env import SCENES

    if config.unseen_scene not in SCENES:
        raise ValueError(f"profile {name!r}: setting unseen_scene = {config.unseen_scene!r}: choose one of "
                         f"{', '.join(SCENES)}")
    from resources.executors import executor_for

    try:  # against the chosen executor's own schema, so a typo names the file it came from
        executor_for(config.executor)
    except ValueError as err:
        raise ValueError(f"{_where(name)}: {err}") from None
    return config


INHERITS = "inherits"  # a profile's key naming the profile it extends (its settings over that one's)


def profile_values(profiles: dict[str, dict[str, Any]], name: str) -> dict[str, Any]:
    """The settings of profile ``name``: those of the profile it ``inherits`` (recursively), with its own over
    them, section by section; so a profile that differs in sizes only writes the sizes."""
    chain: list[str] = []
    while True:
        if name not in profiles:
            raise KeyError(f"unknown profile {name!r}; known: {', '.join(profiles)} (set SWEET_PROFILE"
                           + (f"; {chain[-1]!r} inherits it)" if chain else ")"))
        if name in chain:
            raise ValueError(f"profiles.toml: profile {chain[0]!r} inherits in a cycle ({' -> '.join(chain + [name])})")
        chain.append(name)
        parent = profiles[name].get(INHERITS)
        if parent is None:
            break
        name = parent
    values: dict[str, Any] = {}
    for link in reversed(chain):
        values = merge_settings(values, {k: v for k, v in profiles[link].items() if k != INHERITS})
    return values


def _where(profile: str) -> str:
    """Which configuration a message is about: the profile, and the user's file when one is set."""
    return f"profile {profile!r}" + (f" with SWEET_CONFIG={os.environ['SWEET_CONFIG']}"
                                     if os.environ.get("SWEET_CONFIG") else "")


def _problem(error: dict) -> str:
    loc = [str(x) for x in error["loc"]]
    if len(loc) == 1 and loc[0] in SECTIONS and error["msg"].startswith("Value error, "):
        # the library class's own check: "field = value: why"
        return f"setting {loc[0]}.{error['msg'].removeprefix('Value error, ')}"
    return f"setting {'.'.join(loc)} = {error.get('input')!r}: {error['msg']}"


def merge_settings(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``override`` over ``base``; a section (``[predictor]`` ...) is merged field by field, so a user file
    that sets ``predictor.image_size`` keeps the profile's other predictor settings."""
    merged = dict(base)
    for key, value in override.items():
        if key in SECTIONS and isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def check_names(values: dict[str, Any], profile: str) -> None:
    """Every setting and section field is known; a setting of an earlier version names its new place."""
    where = _where(profile)
    for key in sorted(set(values) - set(SweetConfig.model_fields)):
        hint = f" (it is now {RENAMED[key]})" if key in RENAMED else " (see resources/config.py SweetConfig)"
        raise ValueError(f"{where}: unknown setting {key!r}{hint}")
    for key, section in SECTIONS.items():
        if key not in values:
            continue
        if not isinstance(values[key], dict):
            raise ValueError(f"{where}: setting {key} must be a table of fields, got {values[key]!r}")
        for field_name in sorted(set(values[key]) - set(section.model_fields)):
            raise ValueError(f"{where}: unknown setting {key}.{field_name} (fields of {key}: "
                             f"{', '.join(section.model_fields)})")


def check_sources(config: SweetConfig, profile: str) -> None:
    """Every per-task setting names a task, every episode source is a valid source, every per-task count and
    predictor override is in bounds (checked at load, not mid-run)."""
    from sweet_pipeline.errors import InputError
    from sweet_pipeline.tasks import TASK_NAMES

    # every per-task mapping names known tasks
    for name in ("episode_sources", "task_episodes", "planner_displaced_exemplars", "task_predictor",
                 "task_predictor_training"):
        for task in getattr(config, name):
            if task not in TASK_NAMES:
                raise ValueError(f"profile {profile!r}: {name}.{task}: not a task ({', '.join(TASK_NAMES)})")
    for task in config.episode_sources:
        try:
            config.source_for(task)
        except InputError as err:
            raise ValueError(f"profile {profile!r}: {err}") from None
    for name in ("task_episodes", "planner_displaced_exemplars"):  # per-task counts: not negative
        for task, count in getattr(config, name).items():
            if count < 0:
                raise ValueError(f"profile {profile!r}: {name}.{task} = {count}: must be >= 0")
    # per-task predictor overrides build (bounds checked) when the profile loads, not mid-run
    for name, build in (("task_predictor", config.predictor_for),
                        ("task_predictor_training", config.predictor_training_for)):
        for task in getattr(config, name):
            try:
                build(task)
            except ValueError as err:
                raise ValueError(f"profile {profile!r}: {err}") from None
