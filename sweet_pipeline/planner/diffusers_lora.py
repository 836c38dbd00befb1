"""LoRA on the DiT of a diffusers pipeline loaded from a local directory: add, train, save in
diffusers' LoRA format, load. Shared by the GPU backends (flux-kontext, wan2.2-ti2v), which only
differ in how a training batch becomes a loss (``training_loss``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sweet_pipeline.keyframes.arrows import RULE_PROMPT


def full_prompt(subtask_prompt: str) -> str:
    """The release's form: the rule prompt, then the subtask text."""
    return f"{RULE_PROMPT} {subtask_prompt}"


def local_model_dir(model_path: str, what: str, download_hint: str) -> Path:
    """A complete diffusers model directory on this machine (no hub access), checked component by component."""
    from sweet_pipeline.backends import WeightsMissing, check_diffusers_directory

    try:
        return check_diffusers_directory(model_path, what)
    except WeightsMissing as err:
        raise WeightsMissing(f"{err}; download {download_hint} elsewhere and give its local path") from err


class DiffusersLoraBackend:
    """Needs ``self.pipe`` (a diffusers pipeline with a LoRA loader mixin), ``self.config`` (lora_rank,
    lora_targets, gradient_checkpointing, lr, batch_size, lora_weight_name), ``self.name`` and
    ``training_loss(condition, target, prompts, generator)``."""

    name = "diffusers"
    retrieval_strength = 0.0  # every edit sampled from noise; no exemplar bank

    def without_retrieval(self):
        return self

    @property
    def image_size(self) -> int:
        return self.config.image_size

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
        from peft.utils import get_peft_model_state_dict

        Path(directory).mkdir(parents=True, exist_ok=True)
        type(self.pipe).save_lora_weights(
            str(directory), transformer_lora_layers=get_peft_model_state_dict(self.pipe.transformer),
            weight_name=self.config.lora_weight_name, safe_serialization=True)
        return Path(directory) / self.config.lora_weight_name

    def load_lora(self, directory: Path) -> None:
        self.pipe.load_lora_weights(str(directory), weight_name=self.config.lora_weight_name)

    def training_loss(self, condition: np.ndarray, target: np.ndarray, prompts: list[str],
                      generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError

    def train(self, sample_batch, steps: int, seed: int = 0, log=None) -> list[float]:
        """AdamW on the LoRA weights; batch ``step`` from an RNG seeded by (seed, step)."""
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
                log(f"{self.name} LoRA step {step + 1}/{steps}: loss {np.mean(losses[-100:]):.4f}")
        self.pipe.transformer.eval()
        return losses
