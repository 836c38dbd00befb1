"""Pipeline configuration as a Dagster resource, one profile per deployment."""

from __future__ import annotations

import os
import tomllib
from importlib import resources as importlib_resources

from dagster import ConfigurableResource
from pydantic import Field

DEFAULT_PROFILE = "cpu"
# Reset seeds: training episodes start at seed_base; evaluation draws from HELD_OUT_SEED_BASE on,
# a range no profile's training seeds reach, so held-out trials never reuse a training scene.
HELD_OUT_SEED_BASE = 900_000


class SweetConfig(ConfigurableResource):
    """Sizes and seeds of one run. Every task constant lives in the task specs, not here."""

    profile: str = Field(default=DEFAULT_PROFILE, description="profile name (tiny, cpu, paper)")
    episodes_per_task: int = Field(description="successful scripted demonstrations to keep per task")
    image_size: int = Field(description="agentview side in pixels (square), stored in the dataset")
    heldout_per_task: int = Field(default=0, description="extra episodes from held-out seeds, for evaluation only")
    seed_base: int = Field(default=1000, description="first reset seed of the training episodes")
    max_attempts_factor: float = Field(default=1.5, description="give up after this many x episodes attempts")
    expert_noise: float = Field(default=0.08, description="std of Gaussian noise on the expert's position action")
    planner_backend: str = Field(default="kontext-tiny", description="planner backend (kontext-tiny, flux-kontext)")
    planner_image_size: int = Field(default=128, description="side the planner edits at (frames are resized)")
    planner_base_steps: int = Field(default=700, description="base editor training steps (frame pairs)")
    planner_lora_steps: int = Field(default=250, description="planner LoRA steps (keyframe transitions)")
    planner_batch_size: int = Field(default=16, description="editor training batch size")
    planner_lr: float = Field(default=1e-3, description="editor learning rate (base); LoRA uses lora_lr")
    lora_lr: float = Field(default=1e-3, description="LoRA learning rate")
    arrow_dropout: float = Field(default=0.5, description="probability of training an edit without its cue")
    planner_inference_steps: int = Field(default=8, description="flow-matching Euler steps per edit")
    planner_seed: int = Field(default=0, description="seed of training batches and of sampling noise")
    probe_steps: int = Field(default=600, description="task-state probe training steps")
    torch_threads: int = Field(default=2, description="torch CPU threads for training")
    lpips_weights: str | None = Field(default=None, description="AlexNet state dict for LPIPS; absent = LPIPS "
                                      "reported unavailable")
    annotations_dir: str | None = Field(
        default=None, description="folder with human annotation files <task>.json (sweet-annotations/1); "
        "when a task's file exists it replaces the phase-derived keyframes")

    @property
    def max_attempts(self) -> int:
        return max(self.episodes_per_task, int(self.episodes_per_task * self.max_attempts_factor))


def load_profile(name: str | None = None) -> SweetConfig:
    name = name or os.environ.get("SWEET_PROFILE", DEFAULT_PROFILE)
    profiles = tomllib.loads(importlib_resources.files(__package__).joinpath("profiles.toml").read_text())
    if name not in profiles:
        raise KeyError(f"unknown profile {name!r}; known: {', '.join(profiles)} (set SWEET_PROFILE)")
    return SweetConfig(profile=name, **profiles[name])
