"""Training loop for the editor (base and LoRA), resumable after a kill.

Determinism: batch ``step`` is drawn from an RNG seeded by (seed, step) and the noise from a torch
generator seeded the same way, so a run resumed from a checkpoint follows exactly the trajectory of
an uninterrupted one. Checkpoints (safetensors) hold the trainable parameters, AdamW's moments and
the step; they are written to a temp file and renamed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sweet_pipeline.checkpointing import optimizer_step, resume, save_checkpoint
from sweet_pipeline.planner.data import EditBatch
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 3e-4
    warmup: int = 100
    weight_decay: float = 0.0
    seed: int = 0
    checkpoint_every: int = 200
    grad_clip: float = 1.0


def to_model_space(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 127.5 - 1.0


def from_model_space(x: torch.Tensor) -> np.ndarray:
    # contiguous: safetensors.numpy writes the raw buffer, so a permuted view would be stored scrambled
    return ((x.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).contiguous().numpy()


def train_editor(
    model: torch.nn.Module,
    sample_batch: Callable[[np.random.Generator, int], EditBatch],
    text_encoder: MiniLMTextEncoder,
    cfg: TrainConfig,
    checkpoint_dir: Path,
    log: Callable[[str], None] | None = None,
    progress: bool = True,
    on_step: Callable[[int], None] | None = None,
) -> dict:
    """Train the model's trainable parameters; resume from ``checkpoint_dir`` if a checkpoint is there.

    Returns a summary: losses per step, seconds, steps resumed from.
    """
    params = {n: p for n, p in model.named_parameters() if p.requires_grad}
    opt = torch.optim.AdamW(params.values(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ckpt, start, losses = resume(checkpoint_dir, params, opt, log)
    model.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.steps), desc="editor training", disable=not progress, initial=start, total=cfg.steps)
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        batch = sample_batch(rng, cfg.batch_size)
        tokens, pooled = text_encoder(batch.prompts)
        loss = model.loss(to_model_space(batch.target), to_model_space(batch.condition),
                          to_model_space(batch.source), tokens, pooled, generator=gen)
        losses.append(optimizer_step(loss, params, opt, cfg.lr * min(1.0, (step + 1) / max(cfg.warmup, 1)),
                                     cfg.grad_clip))
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
            save_checkpoint(ckpt, params, opt, step + 1, losses)
        if log and (step + 1) % max(cfg.checkpoint_every, 1) == 0:
            log(f"step {step + 1}/{cfg.steps}: loss {np.mean(losses[-cfg.checkpoint_every:]):.4f}")
        if on_step:
            on_step(step + 1)
    model.eval()
    return {"losses": losses, "seconds": time.perf_counter() - t0, "resumed_from": start,
            "config": asdict(cfg)}
