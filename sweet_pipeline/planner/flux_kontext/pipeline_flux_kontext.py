"""The flux-kontext planner: diffusers' FluxKontextPipeline with a peft LoRA on the DiT only.

Training follows FLUX's rectified-flow recipe: VAE latents, packed 2x2; the condition image's
latents appended to the target's with position ids marked as in ``FluxKontextPipeline``; the DiT
predicts the velocity (noise - x0). The LoRA is saved in diffusers' LoRA format, so
``FluxKontextPipeline.load_lora_weights(dir, weight_name=...)`` loads it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from sweet_pipeline.keyframes.arrows import RULE_PROMPT, draw_cue
from sweet_pipeline.planner.base import ArrowCue
from sweet_pipeline.planner.flux_kontext.configuration_flux_kontext import FluxKontextConfig
from sweet_pipeline.planner.training import to_model_space


def full_prompt(subtask_prompt: str) -> str:
    """The release's form: the rule prompt, then the subtask text."""
    return f"{RULE_PROMPT} {subtask_prompt}"


def load_pipeline(model_path: str, dtype: torch.dtype = torch.bfloat16, device: str = "cuda"):
    from diffusers import FluxKontextPipeline

    path = Path(model_path)
    if not (path / "model_index.json").exists():
        raise FileNotFoundError(f"{path}: not a diffusers FLUX.1-Kontext directory (no model_index.json); "
                                "download FLUX.1-Kontext-dev elsewhere and give its local path")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    return FluxKontextPipeline.from_pretrained(str(path), torch_dtype=dtype, local_files_only=True).to(device)


class FluxKontextPlanner:
    name = "flux-kontext"

    def __init__(self, pipe, config: FluxKontextConfig) -> None:
        self.pipe = pipe
        self.config = config

    # --- LoRA -----------------------------------------------------------------------------------
    def add_lora(self) -> None:
        from peft import LoraConfig

        transformer = self.pipe.transformer
        transformer.requires_grad_(False)
        transformer.add_adapter(LoraConfig(r=self.config.lora_rank, lora_alpha=self.config.lora_rank,
                                           target_modules=self.config.lora_targets, init_lora_weights="gaussian"))
        for name, p in transformer.named_parameters():
            p.requires_grad_("lora_" in name)
        if self.config.gradient_checkpointing:
            transformer.enable_gradient_checkpointing()

    def save_lora(self, directory: Path) -> Path:
        from diffusers import FluxKontextPipeline
        from peft.utils import get_peft_model_state_dict

        Path(directory).mkdir(parents=True, exist_ok=True)
        FluxKontextPipeline.save_lora_weights(
            str(directory), transformer_lora_layers=get_peft_model_state_dict(self.pipe.transformer),
            weight_name=self.config.lora_weight_name, safe_serialization=True)
        return Path(directory) / self.config.lora_weight_name

    def load_lora(self, directory: Path) -> None:
        self.pipe.load_lora_weights(str(directory), weight_name=self.config.lora_weight_name)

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

    def train(self, sample_batch, steps: int, seed: int = 0, log=None) -> list[float]:
        params = [p for p in self.pipe.transformer.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=self.config.lr)
        losses = []
        self.pipe.transformer.train()
        for step in range(steps):
            batch = sample_batch(np.random.default_rng([seed, step]), self.config.batch_size)
            loss = self.training_loss(batch.condition, batch.target, batch.prompts,
                                      generator=torch.Generator().manual_seed(seed * 1_000_003 + step))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if log and (step + 1) % 100 == 0:
                log(f"flux-kontext LoRA step {step + 1}/{steps}: loss {np.mean(losses[-100:]):.4f}")
        self.pipe.transformer.eval()
        return losses

    # --- inference ---------------------------------------------------------------------------------
    def edit_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                   seed: int = 0) -> np.ndarray:
        size = self.config.image_size
        out = []
        for i, (img, prompt, arrow) in enumerate(zip(images, prompts, arrows)):
            cond = img if arrow is None else draw_cue(img, arrow.start_point, arrow.end_point,
                                                     arrow.gripper_transition, arrow.cue)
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
