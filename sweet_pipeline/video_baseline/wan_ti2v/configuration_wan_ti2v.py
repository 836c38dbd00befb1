"""Configuration of the wan2.2-ti2v backend (the paper's video baseline, for a GPU)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class WanTI2VConfig:
    model_path: str = ""  # local Wan2.2-TI2V-5B-Diffusers directory; no hub access
    image_size: int = 480  # square frames; a multiple of the VAE's 16 x the DiT's 2 x 2 patch
    num_frames: int = 81  # the paper's rollout length; must be 4k + 1 (the VAE folds 4 frames)
    lora_rank: int = 32
    lora_targets: list[str] = field(default_factory=lambda: ["to_q", "to_k", "to_v", "to_out.0", "ffn.net.0.proj",
                                                              "ffn.net.2"])
    lr: float = 1e-4
    batch_size: int = 1
    gradient_checkpointing: bool = True
    dtype: str = "bfloat16"  # float32 on the CPU
    num_inference_steps: int = 25
    guidance_scale: float = 5.0
    max_sequence_length: int = 226
    lora_weight_name: str = "sweet_video_lora.safetensors"

    def __post_init__(self) -> None:
        if (self.num_frames - 1) % 4:
            raise ValueError(f"num_frames {self.num_frames} must be 4k + 1 (Wan's VAE folds 4 frames per latent)")
        if self.image_size % 32:
            raise ValueError(f"image_size {self.image_size} must be a multiple of 32 (VAE 16 x patch 2)")
