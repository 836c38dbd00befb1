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

from sweet_pipeline.checkpointing import checkpoint_meta, optimizer_step, resume, save_checkpoint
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
    # wall-clock budget (s): stop at the first step past it, ``steps`` then being a cap. Used to give
    # two models the same training time (the video baseline vs the editor); counted across resumes.
    max_seconds: float | None = None


def to_model_space(images: np.ndarray) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [-1, 1]; leading dims kept (frames of a clip)."""
    return torch.from_numpy(np.ascontiguousarray(images)).movedim(-1, -3).float() / 127.5 - 1.0


def from_model_space(x: torch.Tensor) -> np.ndarray:
    # contiguous: safetensors.numpy writes the raw buffer, so a permuted view would be stored scrambled
    return ((x.clamp(-1, 1) + 1) * 127.5).round().byte().movedim(-3, -1).contiguous().numpy()


def train_editor(
    model: torch.nn.Module,
    sample_batch: Callable[[np.random.Generator, int], EditBatch],
    text_encoder: MiniLMTextEncoder | None,
    cfg: TrainConfig,
    checkpoint_dir: Path,
    log: Callable[[str], None] | None = None,
    progress: bool = True,
    on_step: Callable[[int], None] | None = None,
    loss_fn: Callable[[EditBatch, torch.Generator], torch.Tensor] | None = None,
) -> dict:
    """Train the model's trainable parameters; resume from ``checkpoint_dir`` if a checkpoint is there.

    ``loss_fn(batch, generator)`` replaces the default loss (``model.loss`` on the batch with
    ``text_encoder``'s tokens) for models that encode their own inputs (the diffusers backends).
    Returns a summary: losses per step, seconds, steps resumed from.
    """
    params = {n: p for n, p in model.named_parameters() if p.requires_grad}
    opt = torch.optim.AdamW(params.values(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ckpt, start, losses = resume(checkpoint_dir, params, opt, log)
    spent_before = float(checkpoint_meta(checkpoint_dir).get("seconds", 0.0)) if start else 0.0
    # a budget used up before a kill leaves nothing to train
    end = start if cfg.max_seconds is not None and spent_before >= cfg.max_seconds else cfg.steps
    model.train()
    t0 = time.perf_counter()
    done = start
    bar = tqdm(range(start, end), desc="editor training", disable=not progress, initial=start, total=cfg.steps)
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        batch = sample_batch(rng, cfg.batch_size)
        if loss_fn is not None:
            loss = loss_fn(batch, gen)
        else:
            loss = _default_loss(model, batch, text_encoder, gen)
        losses.append(optimizer_step(loss, params, opt, cfg.lr * min(1.0, (step + 1) / max(cfg.warmup, 1)),
                                     cfg.grad_clip))
        done = step + 1
        spent = spent_before + time.perf_counter() - t0
        out_of_time = cfg.max_seconds is not None and spent >= cfg.max_seconds
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps or out_of_time:
            save_checkpoint(ckpt, params, opt, step + 1, losses, meta={"seconds": spent})
        if log and (step + 1) % max(cfg.checkpoint_every, 1) == 0:
            log(f"step {step + 1}/{cfg.steps}: loss {np.mean(losses[-cfg.checkpoint_every:]):.4f}")
        if on_step:
            on_step(step + 1)
        if out_of_time:
            if log:
                log(f"wall-clock budget of {cfg.max_seconds:.0f} s reached after {step + 1} steps")
            break
    model.eval()
    return {"losses": losses, "seconds": time.perf_counter() - t0, "total_seconds": spent_before +
            time.perf_counter() - t0, "resumed_from": start, "steps_done": done, "config": asdict(cfg)}


def _default_loss(model: torch.nn.Module, batch: EditBatch, text_encoder: MiniLMTextEncoder | None,
                  gen: torch.Generator) -> torch.Tensor:
    # no text for models that ignore it (the autoencoder)
    tokens, pooled = text_encoder(batch.prompts) if text_encoder is not None else (None, None)
    # retrieval-aware batches only reach models that take them (kontext-tiny)
    extra = {} if batch.init is None else {"init": to_model_space(batch.init),
                                           "init_mask": torch.from_numpy(batch.init_mask),
                                           "init_t": torch.from_numpy(batch.init_t).float()}
    return model.loss(to_model_space(batch.target), to_model_space(batch.condition),
                      to_model_space(batch.source), tokens, pooled, generator=gen, **extra)
