"""Tiny, randomly initialised FLUX.1-Kontext and Wan2.2 TI2V parts built locally (no hub access), so the
real flux-kontext and wan2.2-ti2v code paths (pipelines, LoRA training, diffusers LoRA save/load, the
asset graph) run on a CPU in tests. Wan shapes follow diffusers' own Wan2.2 5B fast test (VAE z_dim 48,
patch 2, 16x spatial, 4x temporal). ``save_tiny_*`` write them as local diffusers directories, the layout
a user's downloaded weights have."""

from __future__ import annotations

import torch

WORDS = ("follow the semi-transparent motion marker an arrow shows gripper's movement direction a circle in-place "
         "action colour gives gripper-state transition green open to closed blue yellow red lift red cube step1: "
         "step2: step3: move down grasp lift grasped upward . , can target area on right").split()


def _tokenizer(max_length: int):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(["<pad>", "<unk>", "</s>", *sorted(set(WORDS))])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", eos_token="</s>",
                                   model_max_length=max_length), len(vocab)


def tiny_flux_kontext_pipeline(seed: int = 0):
    from diffusers import AutoencoderKL, FlowMatchEulerDiscreteScheduler, FluxKontextPipeline, FluxTransformer2DModel
    from transformers import CLIPTextConfig, CLIPTextModel, T5Config, T5EncoderModel

    torch.manual_seed(seed)
    tokenizer, vocab = _tokenizer(77)
    tokenizer_2, _ = _tokenizer(128)
    text_encoder = CLIPTextModel(CLIPTextConfig(vocab_size=vocab, hidden_size=32, intermediate_size=37,
                                                num_hidden_layers=2, num_attention_heads=4, projection_dim=32,
                                                max_position_embeddings=77, bos_token_id=0, eos_token_id=2,
                                                pad_token_id=0)).eval()
    text_encoder_2 = T5EncoderModel(T5Config(vocab_size=vocab, d_model=32, d_kv=8, d_ff=37, num_layers=2,
                                             num_heads=4, dropout_rate=0.0)).eval()
    vae = AutoencoderKL(in_channels=3, out_channels=3, block_out_channels=(8, 16),
                        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
                        layers_per_block=1, latent_channels=4, norm_num_groups=4, use_quant_conv=False,
                        use_post_quant_conv=False, shift_factor=0.06, scaling_factor=1.5).eval()
    transformer = FluxTransformer2DModel(patch_size=1, in_channels=16, num_layers=1, num_single_layers=1,
                                         attention_head_dim=16, num_attention_heads=2, joint_attention_dim=32,
                                         pooled_projection_dim=32, axes_dims_rope=(4, 6, 6)).eval()
    scheduler = FlowMatchEulerDiscreteScheduler(use_dynamic_shifting=True, base_shift=0.5, max_shift=1.15,
                                                base_image_seq_len=256, max_image_seq_len=4096)
    return FluxKontextPipeline(scheduler=scheduler, vae=vae, text_encoder=text_encoder, tokenizer=tokenizer,
                               text_encoder_2=text_encoder_2, tokenizer_2=tokenizer_2, transformer=transformer)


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


def save_tiny_flux_kontext(directory, seed: int = 0):
    tiny_flux_kontext_pipeline(seed).save_pretrained(str(directory), safe_serialization=True)
    return directory


def save_tiny_wan_ti2v(directory, seed: int = 0):
    tiny_wan_ti2v_pipeline(seed).save_pretrained(str(directory), safe_serialization=True)
    return directory
