"""wan-tiny behind the registry: trained here from scratch on dense clips (CPU)."""

from __future__ import annotations

from pathlib import Path

from sweet_pipeline.backends import BackendSettings, VideoBackend, tiny_patch_size
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import train_editor
from sweet_pipeline.video_baseline.wan_tiny.configuration_wan_tiny import WanTinyConfig
from sweet_pipeline.video_baseline.wan_tiny.modeling_wan_tiny import WanTiny
from sweet_pipeline.video_baseline.wan_tiny.pipeline_wan_tiny import WanTinyPlanner, load_wan_tiny, save_wan_tiny


class WanTinyBackend(VideoBackend):
    name = "wan-tiny"

    def __init__(self, settings: BackendSettings) -> None:
        super().__init__(settings)
        if settings.device != "cpu":
            raise ValueError("wan-tiny is the CPU video baseline (device 'cpu'); on a GPU use wan2.2-ti2v")
        size = settings.image_size
        self.model_config = WanTinyConfig(**{"image_size": size, "patch_size": tiny_patch_size(size),
                                             "clip_frames": settings.clip_frames,
                                             "num_inference_steps": settings.inference_steps, **settings.options})

    def train(self, sample_batch, train_config, checkpoint_dir: Path, log=None, on_step=None) -> dict:
        self.module = WanTiny(self.model_config)
        text = MiniLMTextEncoder(max_tokens=self.module.config.text_tokens)
        return train_editor(self.module, sample_batch, text, train_config, checkpoint_dir, log=log, on_step=on_step)

    def save(self, directory: Path) -> None:
        save_wan_tiny(self.module, directory)
        self._write_backend_file(directory)

    @classmethod
    def load(cls, directory: Path, *, device: str = "cpu", num_steps: int | None = None) -> WanTinyPlanner:
        if device != "cpu":
            raise ValueError("wan-tiny runs on the CPU (device 'cpu')")
        return WanTinyPlanner(load_wan_tiny(directory), num_steps=num_steps)
