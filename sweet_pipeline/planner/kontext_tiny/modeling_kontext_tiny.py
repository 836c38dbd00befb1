"""kontext-tiny model: diffusers' FluxTransformer2DModel on pixel patches or on the latents of a small
autoencoder (FLUX's own layout), Kontext-style.

Target tokens (the noisy keyframe being generated) and condition tokens (the source frame, with the
cue drawn when there is one) form one sequence; the condition tokens' position ids have first
component 1, as ``FluxKontextPipeline`` builds them, so the transformer tells them apart by RoPE.
Only target tokens are read out. Training is rectified flow: x_t = (1 - t) x0 + t noise.

Latent mode (``latent_channels > 0``): target, condition and source are encoded by the frozen
autoencoder, the flow runs on normalised latents, and the edit is decoded as a change of the source
frame, ``source + D(z) - D(z_source)`` (the decoder's own error cancels where nothing changed).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers import FluxTransformer2DModel

from sweet_pipeline.flow_matching import euler_sample, noised, training_times
from sweet_pipeline.planner.kontext_tiny.autoencoder_kontext_tiny import TinyAutoencoder
from sweet_pipeline.planner.kontext_tiny.configuration_kontext_tiny import KontextTinyConfig


def make_change_head(channels: int) -> nn.Sequential | None:
    """A small full-resolution conv head over (coarse change, source frame) -> (correction, gate
    logit). It starts as "no correction, gate mostly closed"."""
    if not channels:
        return None
    head = nn.Sequential(nn.Conv2d(6, channels, 3, padding=1), nn.GELU(), nn.Conv2d(channels, channels, 3, padding=1),
                         nn.GELU(), nn.Conv2d(channels, 4, 3, padding=1))
    nn.init.zeros_(head[-1].weight)
    nn.init.zeros_(head[-1].bias)
    with torch.no_grad():
        head[-1].bias[3] = -2.0
    return head


def apply_change_head(head: nn.Sequential | None, delta: torch.Tensor, source: torch.Tensor,
                      change_gate: bool = True) -> torch.Tensor:
    """Correction + a per-pixel change gate: the flat table has almost no variance, so SSIM
    collapses under residual speckle; the gate lets the model leave such pixels untouched."""
    if head is None:
        return delta
    out = head(torch.cat([delta, source], dim=1))
    gate = torch.sigmoid(out[:, 3:4]) if change_gate else 1.0
    return gate * (delta + out[:, :3])


class KontextTiny(nn.Module):
    def __init__(self, config: KontextTinyConfig) -> None:
        super().__init__()
        self.config = config
        p = config.patch_size
        self.transformer = FluxTransformer2DModel(
            patch_size=1,
            in_channels=config.token_channels * p * p,
            num_layers=config.num_layers,
            num_single_layers=config.num_single_layers,
            attention_head_dim=config.attention_head_dim,
            num_attention_heads=config.num_attention_heads,
            joint_attention_dim=config.text_dim,
            pooled_projection_dim=config.text_dim,
            axes_dims_rope=config.axes_dims_rope,
        )
        # start as the identity edit: zero residual (the final projection is a Linear)
        nn.init.zeros_(self.transformer.proj_out.weight)
        nn.init.zeros_(self.transformer.proj_out.bias)
        self.autoencoder = None
        if config.latent_channels:
            self.autoencoder = TinyAutoencoder(config.autoencoder_config()).requires_grad_(False)
        self.refine = make_change_head(config.refine_channels) if not config.latent_channels else None
        side = config.token_side
        rows, cols = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
        ids = torch.stack([torch.zeros_like(rows), rows, cols], -1).reshape(-1, 3).float()
        cond_ids = ids.clone()
        cond_ids[:, 0] = 1  # FluxKontextPipeline marks the context image this way
        self.register_buffer("img_ids", torch.cat([ids, cond_ids]), persistent=False)
        self.register_buffer("txt_ids", torch.zeros(config.text_tokens, 3), persistent=False)

    # --- tokens -------------------------------------------------------------------------------
    def patchify(self, images: torch.Tensor) -> torch.Tensor:
        p = self.config.patch_size
        b, c, h, w = images.shape
        x = images.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
        return x.reshape(b, (h // p) * (w // p), c * p * p)

    def unpatchify(self, tokens: torch.Tensor) -> torch.Tensor:
        p, n, c = self.config.patch_size, self.config.token_side, self.config.token_channels
        b = tokens.shape[0]
        x = tokens.reshape(b, n, n, c, p, p).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, c, n * p, n * p)

    # --- latent space (latent mode only) --------------------------------------------------------
    @torch.no_grad()
    def to_latent(self, images: torch.Tensor) -> torch.Tensor:
        return self.autoencoder.encode(images) if self.autoencoder is not None else images

    @torch.no_grad()
    def to_image(self, latents: torch.Tensor, source: torch.Tensor, source_latents: torch.Tensor) -> torch.Tensor:
        """Decode an edit as a change of the plain source frame (pixel mode: the latents are pixels)."""
        if self.autoencoder is None:
            return latents
        change = self.autoencoder.decode(latents) - self.autoencoder.decode(source_latents)
        change = torch.where(change.abs().amax(1, keepdim=True) < self.config.difference_floor, 0.0, change)
        return (source + change).clamp(-1, 1)

    # --- prediction -----------------------------------------------------------------------------
    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor, condition: torch.Tensor, source: torch.Tensor,
                   text_tokens: torch.Tensor, pooled: torch.Tensor, anchor: torch.Tensor | None = None) -> torch.Tensor:
        """Clean target estimate. Images in [-1, 1], (B, 3, S, S), or their latents in latent mode;
        t in [0, 1] (1 = pure noise). ``anchor``: the image the change is added to (default the source;
        the retrieved keyframe with ``anchor_on_init``)."""
        anchor = source if anchor is None else anchor
        n = self.config.tokens_per_image
        tokens = torch.cat([self.patchify(x_t), self.patchify(condition)], dim=1)
        out = self.transformer(
            hidden_states=tokens, encoder_hidden_states=text_tokens, pooled_projections=pooled,
            timestep=t, img_ids=self.img_ids, txt_ids=self.txt_ids, return_dict=False,
        )[0][:, :n]
        delta = apply_change_head(self.refine, self.unpatchify(out), anchor, self.config.change_gate)
        return anchor + delta if self.config.residual_to_source else delta

    def loss(self, target: torch.Tensor, condition: torch.Tensor, source: torch.Tensor, text_tokens: torch.Tensor,
             pooled: torch.Tensor, generator: torch.Generator | None = None, init: torch.Tensor | None = None,
             init_mask: torch.Tensor | None = None, init_t: torch.Tensor | None = None) -> torch.Tensor:
        """Rectified-flow loss on the clean target. With ``init``/``init_mask``/``init_t``, the masked
        samples are trained on the path retrieval-initialised sampling takes: x_t = (1 - t) init + t noise
        at t = init_t (below the retrieval strength), the target still the true keyframe: the model learns
        to correct the retrieved keyframe toward what the actual frame calls for."""
        target, condition, source = (self.to_latent(x) for x in (target, condition, source))
        b = target.shape[0]
        t = training_times(b, generator)
        noise = torch.randn(target.shape, generator=generator)
        start, anchor = target, None
        if init is not None:
            mask = init_mask.view(b)
            t = torch.where(mask, init_t, t)
            start = torch.where(mask.view(b, 1, 1, 1), self.to_latent(init), target)
            if self.config.anchor_on_init:
                anchor = torch.where(mask.view(b, 1, 1, 1), start, source)
        x0 = self.predict_x0(noised(start, noise, t), t, condition, source, text_tokens, pooled, anchor)
        return F.mse_loss(x0, target)

    @torch.no_grad()
    def sample(self, condition: torch.Tensor, source: torch.Tensor, text_tokens: torch.Tensor, pooled: torch.Tensor,
               num_steps: int | None = None, seed: int = 0, init: torch.Tensor | None = None,
               strength: float = 1.0) -> torch.Tensor:
        """Euler sampling (``sweet_pipeline.flow_matching``); returns images in [-1, 1]. ``init`` (images in
        [-1, 1]) with ``strength`` < 1 starts the flow from ``init`` noised to t = strength (SDEdit);
        strength 1 is sampling from pure noise."""
        if not 0.0 < strength <= 1.0:
            raise ValueError(f"strength must be in (0, 1], got {strength}")
        gen = torch.Generator().manual_seed(seed)
        source_image = source
        condition, source = self.to_latent(condition), self.to_latent(source)
        init = self.to_latent(init) if init is not None and strength < 1.0 else None
        anchor = init if self.config.anchor_on_init else None
        x = euler_sample(lambda x_t, t: self.predict_x0(x_t, t, condition, source, text_tokens, pooled, anchor),
                         torch.randn(condition.shape, generator=gen), num_steps or self.config.num_inference_steps,
                         init=init, strength=strength)
        return self.to_image(x, source_image, source).clamp(-1, 1)
