"""flux-kontext behind the registry: FLUX.1-Kontext-dev from a local directory is the base (nothing is
trained for it here; the base artifact records where the weights are and their fingerprint), the
planner LoRA is trained with the editor's resumable loop."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from sweet_pipeline.backends import (
    BACKEND_FILE,
    BackendSettings,
    EditorBackend,
    check_diffusers_directory,
    resize_frames,
    weights_fingerprint,
)
from sweet_pipeline.planner.flux_kontext.configuration_flux_kontext import FluxKontextConfig
from sweet_pipeline.planner.flux_kontext.pipeline_flux_kontext import FluxKontextPlanner, load_pipeline
from sweet_pipeline.planner.training import train_editor

WHAT = "FLUX.1-Kontext-dev"


def _config(settings: BackendSettings) -> FluxKontextConfig:
    return FluxKontextConfig(**{"image_size": settings.image_size, "num_inference_steps": settings.inference_steps,
                                **settings.options})


class FluxKontextBackend(EditorBackend):
    name = "flux-kontext"
    kind = "planner"
    trains_base = False

    def __init__(self, settings: BackendSettings) -> None:
        super().__init__(settings)
        self.config = _config(settings)
        self.planner: FluxKontextPlanner | None = None

    def check_weights(self) -> None:
        check_diffusers_directory(self.config.model_path, WHAT)

    def train_base(self, sample_batch, train_config, checkpoint_dir: Path, log=None) -> dict:
        self.check_weights()
        if log:
            log(f"flux-kontext: the base editor is {WHAT} at {self.config.model_path} (not trained here)")
        return {"losses": [], "seconds": 0.0, "total_seconds": 0.0, "resumed_from": 0, "steps_done": 0}

    def save_base(self, directory: Path) -> None:
        self._write_backend_file(directory, model_path=str(Path(self.config.model_path).resolve()),
                                 config=self.config.__dict__, weights=weights_fingerprint(self.config.model_path))

    def train_lora(self, base_dir: Path, sample_batch, train_config, checkpoint_dir: Path, log=None) -> dict:
        self.check_weights()
        dtype = getattr(torch, self.config.dtype)
        self.planner = FluxKontextPlanner(load_pipeline(self.config.model_path, dtype, self.settings.device),
                                          self.config)
        self.planner.add_lora()
        size = self.config.image_size

        def loss(batch, generator):
            return self.planner.training_loss(resize_frames(batch.condition, size), resize_frames(batch.target, size),
                                              batch.prompts, generator=generator)

        return train_editor(self.planner.pipe.transformer, sample_batch, None, train_config, checkpoint_dir, log=log,
                            loss_fn=loss)

    def save_lora(self, directory: Path, exemplars=None, retrieval_strength: float = 0.0) -> None:
        if retrieval_strength:
            raise ValueError("flux-kontext samples every edit from noise; set planner_retrieval_strength = 0")
        self.planner.save_lora(directory)
        self._write_backend_file(directory, lora_weight_name=self.config.lora_weight_name)

    def parameter_counts(self) -> tuple[int, int]:
        params = list(self.planner.pipe.transformer.parameters())
        return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)

    @classmethod
    def load(cls, base_dir: Path, lora_dir: Path | None, *, device: str = "cpu", num_steps: int | None = None,
             retrieval_strength: float | None = None) -> FluxKontextPlanner:
        if retrieval_strength:
            raise ValueError("flux-kontext has no retrieval-initialised editing (retrieval_strength must be 0)")
        base = json.loads((Path(base_dir) / BACKEND_FILE).read_text())
        config = FluxKontextConfig(**base["config"])
        if num_steps:
            config.num_inference_steps = num_steps
        check_diffusers_directory(base["model_path"], WHAT)
        planner = FluxKontextPlanner(load_pipeline(base["model_path"], getattr(torch, config.dtype), device), config)
        if lora_dir is not None:
            planner.load_lora(lora_dir)
        return planner
