"""LoRA on the DiT of a diffusers pipeline loaded from a local directory: add, train, save in
diffusers' LoRA format, load. Shared by the GPU backends (flux-kontext, wan2.2-ti2v), which only
differ in how a training batch becomes a loss (``training_loss``)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
import torch

from sweet_pipeline.keyframes.arrows import RULE_PROMPT


def full_prompt(subtask_prompt: str) -> str:
    """The release's form: the rule prompt, then the subtask text."""
    return f"{RULE_PROMPT} {subtask_prompt}"


def local_model_dir(model_path: str, what: str, download_hint: str) -> Path:
    """A complete diffusers model directory on this machine (no hub access), checked component by component."""
    from sweet_pipeline.backends import WeightsMissing, check_diffusers_directory

    try:
        return check_diffusers_directory(model_path, what)
    except WeightsMissing as err:
        raise WeightsMissing(f"{err}; download {download_hint} elsewhere and give its local path") from err


class DiffusersLoraBackend(ABC):
    """Needs ``self.pipe`` (a diffusers pipeline with a LoRA loader mixin), ``self.config`` (lora_rank,
    lora_targets, gradient_checkpointing, lr, batch_size, lora_weight_name), ``self.name`` and
    ``training_loss(condition, target, prompts, generator)``."""

    name = "diffusers"
    retrieval_strength = 0.0  # every edit sampled from noise; no exemplar bank

    def without_retrieval(self):
        return self

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def add_lora(self) -> None:
        from peft import LoraConfig

        transformer = self.pipe.transformer
        transformer.requires_grad_(False)
        transformer.add_adapter(LoraConfig(r=self.config.lora_rank, lora_alpha=self.config.lora_rank,
                                           target_modules=self.config.lora_targets, init_lora_weights="gaussian"))
        for name, p in transformer.named_parameters():
            p.requires_grad_("lora_" in name)
        if self.config.gradient_checkpointing:
            transformer.enable_gradient_checkpointing()

    def save_lora(self, directory: Path) -> Path:
        from peft.utils import get_peft_model_state_dict

        Path(directory).mkdir(parents=True, exist_ok=True)
        type(self.pipe).save_lora_weights(
            str(directory), transformer_lora_layers=get_peft_model_state_dict(self.pipe.transformer),
            weight_name=self.config.lora_weight_name, safe_serialization=True)
        return Path(directory) / self.config.lora_weight_name

    def load_lora(self, directory: Path) -> None:
        self.pipe.load_lora_weights(str(directory), weight_name=self.config.lora_weight_name)

    @abstractmethod
    def training_loss(self, condition: np.ndarray, target: np.ndarray, prompts: list[str],
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """The pipeline's own training objective on one batch (each pipeline class defines it)."""

    def train_steps(self, sample_batch, train_config, checkpoint_dir: Path, log=None, on_step=None) -> dict:
        """Train the LoRA (``add_lora`` first) with the editor's resumable loop
        (``sweet_pipeline.planner.training.train_editor``) on batches resized to the configured side;
        returns its training summary."""
        from sweet_pipeline.backends import resize_frames
        from sweet_pipeline.planner.training import train_editor

        size = self.config.image_size

        def loss(batch, generator):
            return self.training_loss(resize_frames(batch.condition, size), resize_frames(batch.target, size),
                                      batch.prompts, generator=generator)

        summary = train_editor(self.pipe.transformer, sample_batch, None, train_config, checkpoint_dir, log=log,
                               loss_fn=loss, on_step=on_step)
        self.pipe.transformer.eval()
        return summary


class LocalDiffusersLora:
    """Registry-side half shared by the backends whose model is a user's local diffusers directory plus a
    LoRA trained here (flux-kontext, wan2.2-ti2v). A subclass of it and of a ``PlannerBackend`` /
    ``VideoBackend`` sets ``weights_name`` (what the directory holds, for messages), ``config_class``,
    ``planner_class`` and ``pipeline_loader`` (``staticmethod(load_pipeline)``), and ``self.config``."""

    weights_name: str
    config_class: type
    planner_class: type
    pipeline_loader = None

    def check_weights(self) -> None:
        from sweet_pipeline.backends import check_diffusers_directory

        check_diffusers_directory(self.config.model_path, self.weights_name)

    @classmethod
    def _planner(cls, config, device: str):
        return cls.planner_class(cls.pipeline_loader(config.model_path, getattr(torch, config.dtype), device), config)

    def _train_lora(self, sample_batch, train_config, checkpoint_dir: Path, log=None, on_step=None) -> dict:
        """LoRA on the DiT, trained by the editor's resumable loop (the pipeline's ``train_steps``)."""
        self.planner = self._planner(self.config, self.settings.device)
        self.planner.add_lora()
        self.module = self.planner.pipe.transformer
        return self.planner.train_steps(sample_batch, train_config, checkpoint_dir, log=log, on_step=on_step)

    def _weights_reference(self) -> dict:
        """Where the local weights are, the configuration they are used with, and their fingerprint."""
        from sweet_pipeline.backends import weights_fingerprint

        return {"model_path": str(Path(self.config.model_path).resolve()), "config": self.config.__dict__,
                "weights": weights_fingerprint(self.config.model_path)}

    @classmethod
    def _from_reference(cls, reference: dict, device: str, num_steps: int | None):
        config = cls.config_class(**reference["config"])
        if num_steps:
            config.num_inference_steps = num_steps
        return cls._planner(config, device)
