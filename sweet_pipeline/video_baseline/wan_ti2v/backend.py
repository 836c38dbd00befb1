"""wan2.2-ti2v behind the registry: Wan2.2 TI2V 5B from a local directory + a LoRA trained on the dense
clips with the editor's resumable loop."""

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
from sweet_pipeline.planner.training import train_editor
from sweet_pipeline.video_baseline.wan_ti2v.configuration_wan_ti2v import WanTI2VConfig
from sweet_pipeline.video_baseline.wan_ti2v.pipeline_wan_ti2v import WanTI2VPlanner, load_pipeline

WHAT = "Wan2.2-TI2V-5B-Diffusers"


class WanTI2VBackend(EditorBackend):
    name = "wan2.2-ti2v"
    kind = "video"

    def __init__(self, settings: BackendSettings) -> None:
        super().__init__(settings)
        self.config = WanTI2VConfig(**{"image_size": settings.image_size, "num_frames": settings.clip_frames,
                                       "num_inference_steps": settings.inference_steps, **settings.options})
        self.planner: WanTI2VPlanner | None = None

    def check_weights(self) -> None:
        check_diffusers_directory(self.config.model_path, WHAT)

    def train(self, sample_batch, train_config, checkpoint_dir: Path, log=None) -> dict:
        self.check_weights()
        self.planner = WanTI2VPlanner(load_pipeline(self.config.model_path, getattr(torch, self.config.dtype),
                                                    self.settings.device), self.config)
        self.planner.add_lora()
        size = self.config.image_size

        def loss(batch, generator):
            return self.planner.training_loss(resize_frames(batch.condition, size), resize_frames(batch.target, size),
                                              batch.prompts, generator=generator)

        return train_editor(self.planner.pipe.transformer, sample_batch, None, train_config, checkpoint_dir, log=log,
                            loss_fn=loss)

    def save(self, directory: Path) -> None:
        self.planner.save_lora(directory)
        self._write_backend_file(directory, model_path=str(Path(self.config.model_path).resolve()),
                                 config=self.config.__dict__, weights=weights_fingerprint(self.config.model_path))

    def parameter_counts(self) -> tuple[int, int]:
        params = list(self.planner.pipe.transformer.parameters())
        return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)

    @classmethod
    def load(cls, directory: Path, *, device: str = "cpu", num_steps: int | None = None) -> WanTI2VPlanner:
        info = json.loads((Path(directory) / BACKEND_FILE).read_text())
        config = WanTI2VConfig(**info["config"])
        if num_steps:
            config.num_inference_steps = num_steps
        check_diffusers_directory(info["model_path"], WHAT)
        planner = WanTI2VPlanner(load_pipeline(info["model_path"], getattr(torch, config.dtype), device), config)
        planner.load_lora(directory)
        return planner
