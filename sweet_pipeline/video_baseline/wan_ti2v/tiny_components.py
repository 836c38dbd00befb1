"""Tiny, randomly initialised Wan2.2 TI2V parts built locally (no hub access), so the real
wan2.2-ti2v code path (pipeline, LoRA training, diffusers LoRA save/load) runs on a CPU in tests.
Shapes follow diffusers' own Wan2.2 5B fast test (VAE z_dim 48, patch 2, 16x spatial, 4x temporal)."""

from __future__ import annotations

import torch

from sweet_pipeline.planner.flux_kontext.tiny_components import _tokenizer


def tiny_wan_ti2v_pipeline(seed: int = 0):
    from diffusers import AutoencoderKLWan, UniPCMultistepScheduler, WanImageToVideoPipeline, WanTransformer3DModel
    from transformers import T5Config, UMT5EncoderModel

    torch.manual_seed(seed)
    tokenizer, vocab = _tokenizer(226)
    text_encoder = UMT5EncoderModel(T5Config(vocab_size=vocab, d_model=32, d_kv=8, d_ff=37, num_layers=2,
                                             num_heads=4, dropout_rate=0.0)).eval()
    vae = AutoencoderKLWan(base_dim=3, z_dim=48, in_channels=12, out_channels=12, is_residual=True, patch_size=2,
                           latents_mean=[0.0] * 48, latents_std=[1.0] * 48, dim_mult=[1, 1, 1, 1], num_res_blocks=1,
                           scale_factor_spatial=16, scale_factor_temporal=4,
                           temperal_downsample=[False, True, True]).eval()
    transformer = WanTransformer3DModel(patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=12,
                                        in_channels=48, out_channels=48, text_dim=32, freq_dim=256, ffn_dim=32,
                                        num_layers=2, cross_attn_norm=True, qk_norm="rms_norm_across_heads",
                                        rope_max_seq_len=32).eval()
    scheduler = UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=3.0)
    return WanImageToVideoPipeline(tokenizer=tokenizer, text_encoder=text_encoder, vae=vae, scheduler=scheduler,
                                   transformer=transformer, expand_timesteps=True)
