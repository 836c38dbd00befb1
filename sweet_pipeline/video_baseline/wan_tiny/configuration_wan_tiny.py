"""Configuration of wan-tiny (validated on construction). Sizes match kontext-tiny's where the two
designs share a part (width, heads, depth, patch, text), so the comparison is dense video vs sparse
edit, not a bigger vs a smaller network."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class WanTinyConfig:
    image_size: int = 128
    patch_size: int = 16  # pixel patches, as kontext-tiny: 64 tokens per frame at 128 px
    # condition frame + generated frames; the last generated frame is the keyframe. Wan2.2's VAE
    # folds 4 frames into one latent frame, so 5 pixel frames stand for a ~17-frame clip; 8 frames cost
    # ~2x more per step (14 vs 6 s a step at B=16 on 1 thread, measured with the other core busy), i.e.
    # half the steps in the same budget.
    clip_frames: int = 5
    num_layers: int = 6  # Wan blocks (self-attention, text cross-attention, MLP); kontext-tiny has 2 + 4
    num_attention_heads: int = 4
    attention_head_dim: int = 48
    ffn_dim: int = 768
    freq_dim: int = 256
    text_dim: int = 384  # MiniLM token states feed the cross-attention (Wan has no pooled text input)
    text_tokens: int = 32
    # the same target parameterisation as kontext-tiny (clean frames as a change of the plain source,
    # a full-resolution conv head with a per-pixel change gate), so neither method gets a trick the
    # other lacks
    residual_to_source: bool = True
    refine_channels: int = 16
    change_gate: bool = True
    num_inference_steps: int = 8

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.clip_frames < 2:
            raise ValueError(f"clip_frames must be >= 2, got {self.clip_frames}")
        if self.attention_head_dim % 6:
            # WanRotaryPosEmbed splits the head into (time, row, col) parts of 2 * (dim // 6) each
            raise ValueError(f"attention_head_dim {self.attention_head_dim} must be a multiple of 6")

    @property
    def tokens_per_frame(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def to_dict(self) -> dict:
        return asdict(self)
