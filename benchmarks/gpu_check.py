"""GPU check of the paper's backends with no downloadable weights: the full-size FLUX.1-Kontext-dev DiT
and the Wan2.2 TI2V 5B DiT, built from their published configurations with random weights (bf16), and
timed on the work the pipeline gives them.

Measured in one run, printed as one summary line (and ``--out`` JSON):
- planner LoRA training: peak GPU memory and seconds per step (rank 32 on the DiT, gradient checkpointing,
  one condition + target image at ``--image-size``, 512 text tokens);
- seconds per edit: the release's 25 denoising steps of the DiT with the condition tokens appended;
- seconds per video clip: ``--frames`` (81) frames at ``--video-size``, 25 steps with classifier-free
  guidance (two DiT passes a step);
- the video / plan latency ratio for a 3-keyframe plan (the paper: ~10 s vs over 400 s on an H20, ~40x).

Only the DiTs are timed: the text encoders and VAEs run once per edit or clip and are a small part of
the cost; the summary says so. ``--tiny`` runs the same code at toy sizes on the CPU (the test).

    python -m benchmarks.gpu_check [--out gpu_check.json]     # on one GPU, under 8 minutes
    python -m benchmarks.gpu_check --tiny --device cpu         # the same code path at toy sizes
"""

from __future__ import annotations

import argparse
import json
import time

import torch

# published transformer configurations (diffusers layout): black-forest-labs/FLUX.1-Kontext-dev and
# Wan-AI/Wan2.2-TI2V-5B-Diffusers, transformer/config.json
FLUX_KONTEXT_DIT = dict(patch_size=1, in_channels=64, num_layers=19, num_single_layers=38, attention_head_dim=128,
                        num_attention_heads=24, joint_attention_dim=4096, pooled_projection_dim=768,
                        guidance_embeds=True, axes_dims_rope=(16, 56, 56))
WAN_TI2V_5B_DIT = dict(patch_size=(1, 2, 2), num_attention_heads=24, attention_head_dim=128, in_channels=48,
                       out_channels=48, text_dim=4096, freq_dim=256, ffn_dim=14336, num_layers=30,
                       cross_attn_norm=True, qk_norm="rms_norm_across_heads", eps=1e-6, rope_max_seq_len=1024)
TINY_FLUX = dict(FLUX_KONTEXT_DIT, num_layers=1, num_single_layers=1, attention_head_dim=16, num_attention_heads=2,
                 joint_attention_dim=32, pooled_projection_dim=32, axes_dims_rope=(4, 6, 6))
TINY_WAN = dict(WAN_TI2V_5B_DIT, num_attention_heads=2, attention_head_dim=12, text_dim=32, ffn_dim=32, num_layers=1,
                rope_max_seq_len=32)
FLUX_LORA_TARGETS = ["to_q", "to_k", "to_v", "to_out.0", "add_q_proj", "add_k_proj", "add_v_proj", "to_add_out",
                     "ff.net.0.proj", "ff.net.2", "ff_context.net.0.proj", "ff_context.net.2", "proj_mlp", "proj_out"]


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _peak_gb(device: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else None


def _build(cls, config: dict, device: str, dtype: torch.dtype):
    # random weights made on the device in the target dtype (a 12B model never exists in fp32 on the host)
    default = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = cls(**config)
    finally:
        torch.set_default_dtype(default)
    return model.eval()


def flux_inputs(model, image_size: int, text_tokens: int, device: str, dtype: torch.dtype):
    """Packed latents of target + condition (FLUX's 8x VAE, 2x2 packing), ids as FluxKontextPipeline builds them."""
    side = image_size // 16
    tokens, channels = side * side, model.config.in_channels
    ids = torch.zeros(tokens, 3, device=device, dtype=dtype)
    ids[:, 1] = torch.arange(side, device=device).repeat_interleave(side).to(dtype)
    ids[:, 2] = torch.arange(side, device=device).repeat(side).to(dtype)
    cond_ids = ids.clone()
    cond_ids[:, 0] = 1
    return dict(
        hidden_states=torch.randn(1, 2 * tokens, channels, device=device, dtype=dtype),
        encoder_hidden_states=torch.randn(1, text_tokens, model.config.joint_attention_dim, device=device, dtype=dtype),
        pooled_projections=torch.randn(1, model.config.pooled_projection_dim, device=device, dtype=dtype),
        txt_ids=torch.zeros(text_tokens, 3, device=device, dtype=dtype), img_ids=torch.cat([ids, cond_ids]),
        guidance=torch.full((1,), 2.5, device=device, dtype=dtype), return_dict=False), tokens


def check_flux(config: dict, image_size: int, steps: int, train_steps: int, device: str, dtype: torch.dtype) -> dict:
    from diffusers import FluxTransformer2DModel
    from peft import LoraConfig

    model = _build(FluxTransformer2DModel, config, device, dtype)
    params = sum(p.numel() for p in model.parameters())
    inputs, tokens = flux_inputs(model, image_size, 512 if device == "cuda" else 8, device, dtype)
    # seconds per edit: the release's denoising steps
    with torch.no_grad():
        model(timestep=torch.full((1,), 0.5, device=device, dtype=dtype), **inputs)  # warm-up
        _sync(device)
        t0 = time.perf_counter()
        for i in range(steps):
            model(timestep=torch.full((1,), 1 - i / steps, device=device, dtype=dtype), **inputs)
        _sync(device)
    edit_s = time.perf_counter() - t0
    # LoRA training step: rank 32 on the DiT, gradient checkpointing, AdamW on the adapters
    model.requires_grad_(False)
    model.add_adapter(LoraConfig(r=32, lora_alpha=32, target_modules=FLUX_LORA_TARGETS, init_lora_weights="gaussian"))
    model.enable_gradient_checkpointing()
    model.train()
    trainable = [p for n, p in model.named_parameters() if "lora_" in n]
    for p in trainable:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(trainable, lr=1e-4)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(train_steps + 1):  # the first is warm-up
        _sync(device)
        t0 = time.perf_counter()
        pred = model(timestep=torch.full((1,), 0.5, device=device, dtype=dtype), **inputs)[0][:, :tokens]
        loss = pred.float().pow(2).mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        _sync(device)
        times.append(time.perf_counter() - t0)
    result = {"flux_parameters": params, "flux_lora_parameters": sum(p.numel() for p in trainable),
              "flux_seconds_per_edit": edit_s, "flux_edit_steps": steps, "flux_image_size": image_size,
              "flux_lora_seconds_per_step": sum(times[1:]) / max(1, len(times) - 1),
              "flux_lora_peak_gb": _peak_gb(device)}
    del model, opt, trainable
    if device == "cuda":
        torch.cuda.empty_cache()
    return result


def check_wan(config: dict, video_size: int, frames: int, steps: int, device: str, dtype: torch.dtype) -> dict:
    from diffusers import WanTransformer3DModel

    model = _build(WanTransformer3DModel, config, device, dtype)
    latent_frames, side = (frames - 1) // 4 + 1, video_size // 16  # Wan2.2's VAE: 4x in time, 16x in space
    hidden = torch.randn(1, model.config.in_channels, latent_frames, side, side, device=device, dtype=dtype)
    text = torch.randn(1, 512 if device == "cuda" else 8, model.config.text_dim, device=device, dtype=dtype)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    with torch.no_grad():
        model(hidden_states=hidden, timestep=torch.full((1,), 500.0, device=device), encoder_hidden_states=text,
              return_dict=False)  # warm-up
        _sync(device)
        t0 = time.perf_counter()
        for i in range(steps):
            for _ in range(2):  # classifier-free guidance: conditional and unconditional passes
                model(hidden_states=hidden, timestep=torch.full((1,), 1000.0 * (1 - i / steps), device=device),
                      encoder_hidden_states=text, return_dict=False)
        _sync(device)
    return {"wan_parameters": sum(p.numel() for p in model.parameters()), "wan_seconds_per_clip":
            time.perf_counter() - t0, "wan_frames": frames, "wan_video_size": video_size, "wan_steps": steps,
            "wan_peak_gb": _peak_gb(device)}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.gpu_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"], help="where to run (default cuda)")
    p.add_argument("--tiny", action="store_true", help="toy model sizes and steps (the CPU test of this script)")
    p.add_argument("--image-size", type=int, default=512, help="planner image side, multiple of 16 (default 512)")
    p.add_argument("--video-size", type=int, default=480, help="video side, multiple of 32 (default 480)")
    p.add_argument("--frames", type=int, default=81, help="frames per clip, 4k + 1 (default 81, the paper's)")
    p.add_argument("--steps", type=int, default=25, help="denoising steps per edit and per clip (default 25)")
    p.add_argument("--train-steps", type=int, default=3, help="timed LoRA training steps after one warm-up "
                   "(default 3)")
    p.add_argument("--keyframes", type=int, default=3, help="keyframes per plan for the latency ratio (default 3)")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)
    if args.image_size % 16 or args.video_size % 32 or (args.frames - 1) % 4:
        p.error("--image-size must be a multiple of 16, --video-size of 32, --frames of the form 4k + 1")
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: torch sees no CUDA device (use --tiny --device cpu for the code-path test)")
    dtype = torch.bfloat16 if args.device == "cuda" else torch.float32
    flux_cfg, wan_cfg = (TINY_FLUX, TINY_WAN) if args.tiny else (FLUX_KONTEXT_DIT, WAN_TI2V_5B_DIT)
    t0 = time.perf_counter()
    result = {"device": torch.cuda.get_device_name() if args.device == "cuda" else "cpu", "tiny": args.tiny,
              **check_flux(flux_cfg, args.image_size, args.steps, args.train_steps, args.device, dtype),
              **check_wan(wan_cfg, args.video_size, args.frames, args.steps, args.device, dtype)}
    result["seconds_per_plan"] = args.keyframes * result["flux_seconds_per_edit"]
    result["seconds_per_video_rollout"] = args.keyframes * result["wan_seconds_per_clip"]
    result["video_to_plan_latency_ratio"] = result["seconds_per_video_rollout"] / result["seconds_per_plan"]
    result["wall_seconds"] = time.perf_counter() - t0

    def gb(v):
        return "n/a" if v is None else f"{v:.1f} GB"

    print(f"gpu_check {result['device']}{' (tiny)' if args.tiny else ''}: FLUX-Kontext DiT "
          f"{result['flux_parameters'] / 1e9:.2f}B, LoRA step {result['flux_lora_seconds_per_step']:.2f} s at "
          f"{gb(result['flux_lora_peak_gb'])} peak, edit {result['flux_seconds_per_edit']:.2f} s "
          f"({args.steps} steps, {args.image_size} px); Wan2.2 TI2V DiT {result['wan_parameters'] / 1e9:.2f}B, "
          f"{args.frames}-frame clip {result['wan_seconds_per_clip']:.1f} s at {gb(result['wan_peak_gb'])} peak; "
          f"{args.keyframes}-keyframe plan {result['seconds_per_plan']:.1f} s vs video "
          f"{result['seconds_per_video_rollout']:.1f} s = {result['video_to_plan_latency_ratio']:.1f}x "
          f"(DiT only; {result['wall_seconds']:.0f} s wall)", flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=1)
    return result


if __name__ == "__main__":
    main()
