"""Configuration of the flux-kontext backend (the paper's planner, for a GPU)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class FluxKontextConfig:
    model_path: str = ""  # local FLUX.1-Kontext-dev directory (diffusers layout); no hub access
    image_size: int = 512  # sides are rounded to a multiple of 16, as in the release
    lora_rank: int = 32
    lora_targets: list[str] = field(default_factory=lambda: [
        "to_q", "to_k", "to_v", "to_out.0", "add_q_proj", "add_k_proj", "add_v_proj", "to_add_out",
        "ff.net.0.proj", "ff.net.2", "ff_context.net.0.proj", "ff_context.net.2", "proj_mlp", "proj_out",
    ])
    lr: float = 1e-4
    steps: int = 6000
    batch_size: int = 1
    gradient_checkpointing: bool = True
    dtype: str = "bfloat16"  # float32 on the CPU
    num_inference_steps: int = 25
    guidance_scale: float = 2.5
    max_sequence_length: int = 128
    lora_weight_name: str = "sweet_planner_lora.safetensors"

    def __post_init__(self) -> None:
        if self.image_size % 16:
            raise ValueError(f"image_size {self.image_size} must be a multiple of 16 (FLUX latent packing)")
