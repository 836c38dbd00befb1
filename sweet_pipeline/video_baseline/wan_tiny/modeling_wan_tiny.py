"""wan-tiny model: diffusers' WanTransformer3DModel on pixel patches, Wan2.2-TI2V-style.

The clip is (condition frame, x_1 .. x_{T-1}); as in Wan2.2 TI2V (``expand_timesteps``), the first
frame is given clean and kept fixed, its tokens carry timestep 0 and the generated frames' tokens the
current noise level. Training is rectified flow on the generated frames, x_t = (1 - t) x0 + t noise.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers import WanTransformer3DModel

from sweet_pipeline.flow_matching import euler_sample, noised, training_times
from sweet_pipeline.planner.kontext_tiny.modeling_kontext_tiny import apply_change_head, make_change_head
from sweet_pipeline.video_baseline.wan_tiny.configuration_wan_tiny import WanTinyConfig


class WanTiny(nn.Module):
    def __init__(self, config: WanTinyConfig) -> None:
        super().__init__()
        self.config = config
        p = config.patch_size
        self.transformer = WanTransformer3DModel(
            patch_size=(1, p, p),
            num_attention_heads=config.num_attention_heads,
            attention_head_dim=config.attention_head_dim,
            in_channels=3,
            out_channels=3,
            text_dim=config.text_dim,
            freq_dim=config.freq_dim,
            ffn_dim=config.ffn_dim,
            num_layers=config.num_layers,
            cross_attn_norm=True,
            qk_norm="rms_norm_across_heads",
            rope_max_seq_len=max(64, config.clip_frames, config.image_size // p),
        )
        # start as "nothing moves": zero change of the source (the final projection is a Linear)
        nn.init.zeros_(self.transformer.proj_out.weight)
        nn.init.zeros_(self.transformer.proj_out.bias)
        self.refine = make_change_head(config.refine_channels)  # kontext-tiny's head, per frame

    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor, condition: torch.Tensor, source: torch.Tensor,
                   text_tokens: torch.Tensor) -> torch.Tensor:
        """Clean estimate of the generated frames. ``x_t`` (B, T-1, 3, S, S) noisy frames, ``condition``
        and ``source`` (B, 3, S, S), all in [-1, 1]; ``t`` (B,) in [0, 1] (1 = pure noise)."""
        b, n = x_t.shape[:2]
        clip = torch.cat([condition[:, None], x_t], dim=1)  # (B, T, 3, S, S)
        per_frame = self.config.tokens_per_frame
        # per-token timesteps (Wan2.2 TI2V): 0 on the condition frame, the noise level elsewhere
        timestep = torch.cat([torch.zeros(b, per_frame), (t * 1000.0)[:, None].expand(b, n * per_frame)], dim=1)
        out = self.transformer(hidden_states=clip.permute(0, 2, 1, 3, 4), timestep=timestep,
                               encoder_hidden_states=text_tokens, return_dict=False)[0]
        delta = out.permute(0, 2, 1, 3, 4)[:, 1:]  # (B, T-1, 3, S, S); the condition frame is not read out
        src = source[:, None].expand_as(delta)
        flat = apply_change_head(self.refine, delta.reshape(-1, *delta.shape[2:]), src.reshape(-1, *src.shape[2:]),
                                 self.config.change_gate)
        delta = flat.reshape(delta.shape)
        return src + delta if self.config.residual_to_source else delta

    def loss(self, target: torch.Tensor, condition: torch.Tensor, source: torch.Tensor, text_tokens: torch.Tensor,
             pooled: torch.Tensor | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """``target`` (B, T-1, 3, S, S): the clip's frames after the condition. ``pooled`` is unused (Wan
        reads text through cross-attention only); it is accepted so the editor's loop trains this too."""
        b = target.shape[0]
        t = training_times(b, generator)
        noise = torch.randn(target.shape, generator=generator)
        x0 = self.predict_x0(noised(target, noise, t), t, condition, source, text_tokens)
        return F.mse_loss(x0, target)

    @torch.no_grad()
    def sample(self, condition: torch.Tensor, source: torch.Tensor, text_tokens: torch.Tensor,
               num_steps: int | None = None, seed: int = 0) -> torch.Tensor:
        """Euler sampling of the whole clip (``sweet_pipeline.flow_matching``); returns the generated
        frames (B, T-1, 3, S, S) in [-1, 1]."""
        gen = torch.Generator().manual_seed(seed)
        b = condition.shape[0]
        noise = torch.randn((b, self.config.clip_frames - 1, *condition.shape[1:]), generator=gen)
        x = euler_sample(lambda x_t, t: self.predict_x0(x_t, t, condition, source, text_tokens), noise,
                         num_steps or self.config.num_inference_steps)
        return x.clamp(-1, 1)
