"""kontext-tiny's autoencoder: FLUX edits in the latent space of its VAE; this is the small CPU stand-in.

A plain convolutional autoencoder, 8x spatial downsampling (as FLUX's VAE), ``latent_channels``
channels, latents normalised by a shift and scale measured on the training frames (FLUX's
``shift_factor`` / ``scaling_factor``). Deterministic (no KL term): only the decoder's rendering is
used, never sampling from the latent prior.

Why not diffusers' ``AutoencoderKL`` at a small config: measured on 2 cores, one B=16 training step at
128 px took 2.8 s with block_out_channels (16, 32, 64, 128) against 0.3 s for this network on 64 px
crops (it is fully convolutional, so it trains on crops and runs on whole frames); see
docs/BENCHMARKS.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class TinyAutoencoderConfig:
    latent_channels: int = 8
    width: int = 32  # channels at 1/2 resolution; 2x and 4x that at 1/4 and 1/8
    crop: int = 64  # training crop side (px)
    downsample: int = 8  # 8 (FLUX's VAE) or 4
    shift: float = 0.0  # latent normalisation, (z - shift) * scale: set from data after training
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.downsample not in (4, 8):
            raise ValueError(f"autoencoder downsample must be 4 or 8, got {self.downsample}")

    def to_dict(self) -> dict:
        return asdict(self)


class _Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.a = nn.Conv2d(channels, channels, 3, padding=1)
        self.b = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.b(F.silu(self.a(F.silu(x))))


class TinyAutoencoder(nn.Module):
    def __init__(self, config: TinyAutoencoderConfig) -> None:
        super().__init__()
        self.config = config
        w, c = config.width, config.latent_channels
        widths = [w, 2 * w, 4 * w][: {4: 2, 8: 3}[config.downsample]]
        down, up = [], []
        for i, ch in enumerate(widths):
            down += [nn.Conv2d(3 if i == 0 else widths[i - 1], ch, 4, 2, 1), _Residual(ch)]
        self.encoder = nn.Sequential(*down, nn.SiLU(), nn.Conv2d(widths[-1], c, 1))
        up = [nn.Conv2d(c, widths[-1], 3, padding=1), _Residual(widths[-1]), _Residual(widths[-1])]
        for i in range(len(widths) - 1, 0, -1):
            up += [nn.Upsample(scale_factor=2), nn.Conv2d(widths[i], widths[i - 1], 3, padding=1),
                   _Residual(widths[i - 1])]
        self.decoder = nn.Sequential(*up, nn.SiLU(), nn.Upsample(scale_factor=2), nn.Conv2d(w, 3, 3, padding=1))

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Images in [-1, 1], (B, 3, H, W) -> normalised latents (B, C, H/8, W/8)."""
        return (self.encoder(images) - self.config.shift) * self.config.scale

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.decoder(latents / self.config.scale + self.config.shift)

    def loss(self, target: torch.Tensor, condition: torch.Tensor, source: torch.Tensor, text_tokens=None,
             pooled=None, generator: torch.Generator | None = None) -> torch.Tensor:
        """Reconstruction (L1 + MSE) of random crops of the batch's frames. The signature is the
        editors' so that the same resumable loop (planner.training.train_editor) trains it."""
        images = torch.cat([target, source])
        side, crop = images.shape[-1], self.config.crop
        if crop < side:
            # offsets on the latent grid, so crops see the same alignment as whole frames
            d = self.config.downsample
            oy, ox = (torch.randint(0, (side - crop) // d + 1, (2,), generator=generator) * d).tolist()
            images = images[..., oy:oy + crop, ox:ox + crop]
        recon = self.decoder(self.encoder(images))
        return (recon - images).abs().mean() + F.mse_loss(recon, images)

    @torch.no_grad()
    def fit_normalisation(self, images: torch.Tensor) -> None:
        """Set shift and scale so that latents of ``images`` have mean 0 and standard deviation 1."""
        z = self.encoder(images)
        self.config.shift = float(z.mean())
        self.config.scale = float(1.0 / (z.std() + 1e-6))
