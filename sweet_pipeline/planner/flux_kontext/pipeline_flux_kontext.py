"""The flux-kontext planner: diffusers' FluxKontextPipeline with a peft LoRA on the DiT only.

Training follows FLUX's rectified-flow recipe: VAE latents, packed 2x2; the condition image's
latents appended to the target's with position ids marked as in ``FluxKontextPipeline``; the DiT
predicts the velocity (noise - x0). The LoRA is saved in diffusers' LoRA format, so
``FluxKontextPipeline.load_lora_weights(dir, weight_name=...)`` loads it.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from sweet_pipeline.planner.base import ArrowCue, cue_frames
from sweet_pipeline.planner.diffusers_lora import DiffusersLoraBackend, full_prompt, local_model_dir
from sweet_pipeline.planner.flux_kontext.configuration_flux_kontext import FluxKontextConfig
from sweet_pipeline.planner.training import to_model_space


def load_pipeline(model_path: str, dtype: torch.dtype = torch.bfloat16, device: str = "cuda"):
    from diffusers import FluxKontextPipeline

    path = local_model_dir(model_path, "FLUX.1-Kontext", "FLUX.1-Kontext-dev")
    return FluxKontextPipeline.from_pretrained(str(path), torch_dtype=dtype, local_files_only=True).to(device)


class FluxKontextPlanner(DiffusersLoraBackend):
    name = "flux-kontext"

    def __init__(self, pipe, config: FluxKontextConfig) -> None:
        self.pipe = pipe
        self.config = config

    # --- training ---------------------------------------------------------------------------------
    def _latents(self, images: torch.Tensor) -> torch.Tensor:
        vae = self.pipe.vae
        latents = vae.encode(images.to(vae.device, vae.dtype)).latent_dist.sample()
        return (latents - vae.config.shift_factor) * vae.config.scaling_factor

    def training_loss(self, condition: np.ndarray, target: np.ndarray, prompts: list[str],
                      generator: torch.Generator | None = None) -> torch.Tensor:
        pipe = self.pipe
        device, dtype = pipe.transformer.device, pipe.transformer.dtype
        with torch.no_grad():
            x0 = self._latents(to_model_space(target))
            cond = self._latents(to_model_space(condition))
            prompt_embeds, pooled, text_ids = pipe.encode_prompt(
                prompt=[full_prompt(p) for p in prompts], prompt_2=None, device=device,
                max_sequence_length=self.config.max_sequence_length)
        b, c, h, w = x0.shape
        t = torch.sigmoid(torch.randn(b, generator=generator)).to(device, dtype)
        noise = torch.randn(x0.shape, generator=generator).to(device, dtype)
        x_t = (1 - t.view(b, 1, 1, 1)) * x0 + t.view(b, 1, 1, 1) * noise
        packed = pipe._pack_latents(x_t, b, c, h, w)
        packed_cond = pipe._pack_latents(cond, b, c, h, w)
        ids = pipe._prepare_latent_image_ids(b, h // 2, w // 2, device, dtype)
        cond_ids = ids.clone()
        cond_ids[..., 0] = 1
        guidance = (torch.full((b,), self.config.guidance_scale, device=device, dtype=dtype)
                    if pipe.transformer.config.guidance_embeds else None)
        pred = pipe.transformer(
            hidden_states=torch.cat([packed, packed_cond], dim=1), timestep=t, guidance=guidance,
            pooled_projections=pooled, encoder_hidden_states=prompt_embeds, txt_ids=text_ids,
            img_ids=torch.cat([ids, cond_ids], dim=0), return_dict=False)[0][:, : packed.shape[1]]
        velocity = pipe._pack_latents(noise - x0, b, c, h, w)
        return F.mse_loss(pred.float(), velocity.float())

    # --- inference ---------------------------------------------------------------------------------
    def edit_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                   seed: int = 0) -> np.ndarray:
        size = self.config.image_size
        out = []
        for i, (img, cond, prompt) in enumerate(zip(images, cue_frames(images, arrows), prompts)):
            result = self.pipe(
                image=Image.fromarray(cond).resize((size, size)), prompt=full_prompt(prompt), height=size, width=size,
                max_area=size * size, _auto_resize=False, num_inference_steps=self.config.num_inference_steps,
                guidance_scale=self.config.guidance_scale, max_sequence_length=self.config.max_sequence_length,
                generator=torch.Generator().manual_seed(seed + i), output_type="np",
            ).images[0]
            frame = (np.clip(result, 0, 1) * 255).round().astype(np.uint8)
            if frame.shape[0] != img.shape[0]:
                frame = np.asarray(Image.fromarray(frame).resize(img.shape[:2][::-1], Image.BICUBIC))
            out.append(frame)
        return np.stack(out)
