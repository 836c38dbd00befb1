"""wan-tiny as a planner: weights in, clips and keyframes out. Owns no training code (the editor's
resumable loop trains it: ``sweet_pipeline.planner.training.train_editor``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from safetensors.torch import load_file, save_file

from sweet_pipeline.planner.base import ArrowCue, cue_frames
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import from_model_space, to_model_space
from sweet_pipeline.video_baseline.wan_tiny.configuration_wan_tiny import WanTinyConfig
from sweet_pipeline.video_baseline.wan_tiny.modeling_wan_tiny import WanTiny

WEIGHTS = "wan_tiny.safetensors"
CONFIG = "config.json"


def save_wan_tiny(model: WanTiny, directory: Path) -> None:
    directory = Path(directory)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(directory / WEIGHTS))
    (directory / CONFIG).write_text(json.dumps(model.config.to_dict(), indent=1))


def load_wan_tiny(directory: Path) -> WanTiny:
    directory = Path(directory)
    if not (directory / WEIGHTS).exists():
        raise FileNotFoundError(f"{directory}: no {WEIGHTS} (not a wan-tiny checkpoint)")
    model = WanTiny(WanTinyConfig(**json.loads((directory / CONFIG).read_text())))
    model.load_state_dict(load_file(str(directory / WEIGHTS)))
    return model.eval()


class WanTinyPlanner:
    """``edit_batch`` rolls out the dense clip of each subtask and returns its last frame (the paper's
    protocol for the video baseline); ``rollout_batch`` returns the whole clip."""

    name = "wan-tiny"

    def __init__(self, model: WanTiny, text_encoder: MiniLMTextEncoder | None = None,
                 num_steps: int | None = None, batch_size: int = 8) -> None:
        self.model = model.eval()
        self.text_encoder = text_encoder or MiniLMTextEncoder(max_tokens=model.config.text_tokens)
        self.num_steps = num_steps or model.config.num_inference_steps
        self.batch_size = batch_size

    @classmethod
    def from_pretrained(cls, directory: Path, **kwargs) -> WanTinyPlanner:
        return cls(load_wan_tiny(directory), **kwargs)

    def rollout_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                      seed: int = 0) -> np.ndarray:
        """(N, H, W, 3) uint8 frames -> (N, T-1, H, W, 3) uint8 generated clips."""
        size = self.model.config.image_size
        images = np.asarray(images)
        if images.shape[1:] != (size, size, 3):
            raise ValueError(f"wan-tiny was trained at {size} px; got frames of shape {images.shape[1:]}")
        conditions = cue_frames(images, arrows)
        out = []
        for i in range(0, len(images), self.batch_size):
            sl = slice(i, i + self.batch_size)
            tokens, _ = self.text_encoder(prompts[sl])
            x = self.model.sample(to_model_space(conditions[sl]), to_model_space(images[sl]), tokens,
                                  num_steps=self.num_steps, seed=seed + i)
            out.append(from_model_space(x))
        return np.concatenate(out)

    def edit_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                   seed: int = 0) -> np.ndarray:
        return self.rollout_batch(images, prompts, arrows, seed=seed)[:, -1]
