"""Configuration of kontext-tiny (validated on construction)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from sweet_pipeline.planner.kontext_tiny.autoencoder_kontext_tiny import TinyAutoencoderConfig


@dataclass
class KontextTinyConfig:
    image_size: int = 128
    patch_size: int = 16  # pixel patches: 64 tokens per 128 px image (measurement in docs/DESIGN.md)
    num_layers: int = 2  # FLUX double-stream (joint text/image) blocks
    num_single_layers: int = 4  # FLUX single-stream blocks
    num_attention_heads: int = 4
    attention_head_dim: int = 48
    axes_dims_rope: tuple[int, int, int] = (8, 20, 20)  # (image index, row, col); sums to the head dim
    text_dim: int = 384  # MiniLM
    text_tokens: int = 32
    # Prediction target: the clean target, as a change of the plain source frame. Predicting the
    # velocity left residual speckle after few Euler steps (STACK feasibility run); x0 as a residual
    # keeps the untouched background exact and the last sampler step returns a clean estimate.
    residual_to_source: bool = True
    # A small full-resolution conv head over (coarse patch output, source frame): pixel patches
    # decoded by a linear layer leave 16 px blocks, which SSIM punishes; the head smooths across them
    # and gates the change per pixel.
    refine_channels: int = 16
    # Retrieval-initialised edits as a change of the retrieved keyframe, x0 = init + delta, instead of a
    # change of the source frame (issue #19): the edit starts from an exemplar chosen by the cue, and a
    # residual to the source lets the bottleneck of 16 px patches pull its arm back to the source pose.
    # A LoRA-time setting (stored with the LoRA); samples without a retrieved keyframe keep the source.
    anchor_on_init: bool = False
    # The LoRA stage also trains the full-resolution change head (refine_channels), saved with the LoRA: the
    # head that gates each pixel's change was fitted to source-anchored edits in the base stage. LoRA-time.
    lora_trains_change_head: bool = False
    change_gate: bool = True
    num_inference_steps: int = 8
    # Latent mode (FLUX's design: the DiT edits VAE latents): 0 = pixel patches; > 0 = the channels of
    # the autoencoder (autoencoder_kontext_tiny) whose latents the transformer edits, patch_size then
    # being in latent cells. Chosen by measurement (docs/BENCHMARKS.md).
    latent_channels: int = 0
    autoencoder: dict = field(default_factory=dict)  # TinyAutoencoderConfig fields
    # decoded changes below this (in [-1, 1] units) are dropped: the edit is source + D(z) - D(z_source),
    # and the flat table would otherwise carry the decoder's small differences as speckle
    difference_floor: float = 0.03
    lora_rank: int = 32
    lora_targets: list[str] = field(default_factory=lambda: [
        "to_q", "to_k", "to_v", "to_out.0", "add_q_proj", "add_k_proj", "add_v_proj", "to_add_out",
        "ff.net.0.proj", "ff.net.2", "ff_context.net.0.proj", "ff_context.net.2", "proj_mlp", "proj_out",
        "x_embedder",
    ])

    def __post_init__(self) -> None:
        if self.latent_channels and self.image_size % (self.downsample * self.patch_size):
            raise ValueError(f"image_size {self.image_size} is not a multiple of {self.downsample} x patch_size "
                             f"{self.patch_size} (latent mode: the autoencoder's downsampling, then patches)")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if sum(self.axes_dims_rope) != self.attention_head_dim:
            raise ValueError(f"axes_dims_rope {self.axes_dims_rope} must sum to attention_head_dim "
                             f"{self.attention_head_dim}")
        self.axes_dims_rope = tuple(self.axes_dims_rope)

    def autoencoder_config(self) -> TinyAutoencoderConfig:
        """The autoencoder of latent mode (its fields from ``autoencoder``, channels from ``latent_channels``)."""
        return TinyAutoencoderConfig(**{**self.autoencoder, "latent_channels": self.latent_channels})

    @property
    def downsample(self) -> int:
        return self.autoencoder_config().downsample if self.latent_channels else 1

    @property
    def token_side(self) -> int:
        side = self.image_size // self.downsample
        return side // self.patch_size

    @property
    def tokens_per_image(self) -> int:
        return self.token_side ** 2

    @property
    def token_channels(self) -> int:
        return self.latent_channels or 3

    def to_dict(self) -> dict:
        return asdict(self)
