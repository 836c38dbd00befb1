"""wan2.2-ti2v behind the registry: Wan2.2 TI2V 5B from a local directory + a LoRA trained on the dense
clips with the editor's resumable loop."""

from __future__ import annotations

import json
from pathlib import Path

from sweet_pipeline.backends import BACKEND_FILE, BackendSettings, VideoBackend
from sweet_pipeline.planner.diffusers_lora import LocalDiffusersLora
from sweet_pipeline.video_baseline.wan_ti2v.configuration_wan_ti2v import WanTI2VConfig
from sweet_pipeline.video_baseline.wan_ti2v.pipeline_wan_ti2v import WanTI2VPlanner, load_pipeline


class WanTI2VBackend(LocalDiffusersLora, VideoBackend):
    name = "wan2.2-ti2v"
    weights_name = "Wan2.2-TI2V-5B-Diffusers"
    config_class = WanTI2VConfig
    planner_class = WanTI2VPlanner
    pipeline_loader = staticmethod(load_pipeline)

    def __init__(self, settings: BackendSettings) -> None:
        super().__init__(settings)
        self.config = WanTI2VConfig(**{"image_size": settings.image_size, "num_frames": settings.clip_frames,
                                       "num_inference_steps": settings.inference_steps, **settings.options})
        self.planner: WanTI2VPlanner | None = None

    def train(self, sample_batch, train_config, checkpoint_dir: Path, log=None, on_step=None) -> dict:
        return self._train_lora(sample_batch, train_config, checkpoint_dir, log, on_step)

    def save(self, directory: Path) -> None:
        self.planner.save_lora(directory)
        self._write_backend_file(directory, **self._weights_reference())

    @classmethod
    def load(cls, directory: Path, *, device: str = "cpu", num_steps: int | None = None) -> WanTI2VPlanner:
        planner = cls._from_reference(json.loads((Path(directory) / BACKEND_FILE).read_text()), device, num_steps)
        planner.load_lora(directory)
        return planner
