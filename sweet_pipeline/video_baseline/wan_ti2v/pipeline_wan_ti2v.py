"""The wan2.2-ti2v video baseline: diffusers' WanImageToVideoPipeline with ``expand_timesteps`` (the
Wan2.2 TI2V 5B mode: the image's latent is the clean first latent frame, its tokens at timestep 0)
and a peft LoRA on the DiT only, saved in diffusers' LoRA format.

Training follows Wan's flow matching: VAE latents of the dense clip, normalised by the VAE's
latents_mean/std; the first latent frame is the condition (the arrow frame) and stays clean; the DiT
predicts the velocity (noise - x0) of the other frames. The last decoded frame is the keyframe.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from sweet_pipeline.planner.base import ArrowCue, cue_frames
from sweet_pipeline.planner.diffusers_lora import DiffusersLoraBackend, full_prompt, local_model_dir
from sweet_pipeline.planner.training import to_model_space
from sweet_pipeline.video_baseline.wan_ti2v.configuration_wan_ti2v import WanTI2VConfig


def load_pipeline(model_path: str, dtype: torch.dtype = torch.bfloat16, device: str = "cuda"):
    from diffusers import AutoencoderKLWan, WanImageToVideoPipeline

    path = local_model_dir(model_path, "Wan2.2 TI2V", "Wan2.2-TI2V-5B-Diffusers")
    # the VAE in float32 (diffusers' advice for Wan); TI2V = the I2V pipeline with expand_timesteps
    vae = AutoencoderKLWan.from_pretrained(str(path), subfolder="vae", torch_dtype=torch.float32, local_files_only=True)
    pipe = WanImageToVideoPipeline.from_pretrained(str(path), vae=vae, torch_dtype=dtype, local_files_only=True,
                                                   expand_timesteps=True)
    return pipe.to(device)


class WanTI2VPlanner(DiffusersLoraBackend):
    name = "wan2.2-ti2v"

    def __init__(self, pipe, config: WanTI2VConfig) -> None:
        if not pipe.config.expand_timesteps:
            raise ValueError("the pipeline must be built with expand_timesteps=True (Wan2.2 TI2V)")
        self.pipe = pipe
        self.config = config

    # --- training ---------------------------------------------------------------------------------
    def _latents(self, video: torch.Tensor) -> torch.Tensor:
        """(B, 3, F, H, W) in [-1, 1] -> normalised latents, as the pipeline normalises its condition."""
        vae = self.pipe.vae
        latents = vae.encode(video.to(vae.device, vae.dtype)).latent_dist.mode()
        mean = torch.tensor(vae.config.latents_mean).view(1, -1, 1, 1, 1).to(latents)
        std = torch.tensor(vae.config.latents_std).view(1, -1, 1, 1, 1).to(latents)
        return (latents - mean) / std

    def training_loss(self, condition: np.ndarray, clip: np.ndarray, prompts: list[str],
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """``condition`` (B, H, W, 3) the arrow frame; ``clip`` (B, F-1, H, W, 3) the frames after it."""
        pipe = self.pipe
        device, dtype = pipe.transformer.device, pipe.transformer.dtype
        with torch.no_grad():
            video = torch.cat([to_model_space(condition)[:, None], to_model_space(clip)], dim=1)  # B, F, 3, H, W
            x0 = self._latents(video.permute(0, 2, 1, 3, 4)).to(dtype)
            prompt_embeds, _ = pipe.encode_prompt(prompt=[full_prompt(p) for p in prompts],
                                                  do_classifier_free_guidance=False, device=device,
                                                  max_sequence_length=self.config.max_sequence_length)
        b, _, f, h, w = x0.shape
        t = torch.sigmoid(torch.randn(b, generator=generator)).to(device, dtype)
        noise = torch.randn(x0.shape, generator=generator).to(device, dtype)
        mask = torch.ones(1, 1, f, h, w, device=device, dtype=dtype)
        mask[:, :, 0] = 0  # the first latent frame is the clean condition (expand_timesteps)
        x_t = (1 - mask) * x0 + mask * ((1 - t.view(b, 1, 1, 1, 1)) * x0 + t.view(b, 1, 1, 1, 1) * noise)
        p_t, p_h, p_w = pipe.transformer.config.patch_size
        timestep = (mask[0, 0][::p_t, ::p_h, ::p_w].flatten()[None] * t[:, None] * 1000.0)  # (B, seq)
        pred = pipe.transformer(hidden_states=x_t, timestep=timestep, encoder_hidden_states=prompt_embeds,
                                return_dict=False)[0]
        return F.mse_loss(pred[:, :, 1:].float(), (noise - x0)[:, :, 1:].float())

    # --- inference ---------------------------------------------------------------------------------
    def rollout_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                      seed: int = 0) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, num_frames - 1, H, W, 3) uint8: the clip after the condition frame."""
        size = self.config.image_size
        out = []
        for i, (img, cond, prompt) in enumerate(zip(images, cue_frames(images, arrows), prompts)):
            frames = self.pipe(
                image=Image.fromarray(cond).resize((size, size)), prompt=full_prompt(prompt), height=size,
                width=size, num_frames=self.config.num_frames, num_inference_steps=self.config.num_inference_steps,
                guidance_scale=self.config.guidance_scale, max_sequence_length=self.config.max_sequence_length,
                generator=torch.Generator().manual_seed(seed + i), output_type="np",
            ).frames[0][1:]
            clip = (np.clip(frames, 0, 1) * 255).round().astype(np.uint8)
            if clip.shape[1] != img.shape[0]:
                clip = np.stack([np.asarray(Image.fromarray(f).resize(img.shape[:2][::-1], Image.BICUBIC))
                                 for f in clip])
            out.append(clip)
        return np.stack(out)

    def edit_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                   seed: int = 0) -> np.ndarray:
        return self.rollout_batch(images, prompts, arrows, seed=seed)[:, -1]
