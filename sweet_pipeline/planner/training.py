"""Training loop for the editor (base and LoRA), resumable after a kill.

Determinism: batch ``step`` is drawn from an RNG seeded by (seed, step) and the noise from a torch
generator seeded the same way, so a run resumed from a checkpoint follows exactly the trajectory of
an uninterrupted one. Checkpoints (safetensors) hold the trainable parameters, AdamW's moments and
the step; they are written to a temp file and renamed.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from sweet_pipeline.planner.data import EditBatch
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder

CHECKPOINT = "checkpoint.safetensors"
CHECKPOINT_META = "checkpoint.json"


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
    return ((x.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).numpy()


def _save(path: Path, params: dict[str, torch.nn.Parameter], opt: torch.optim.Optimizer, step: int,
          losses: list[float]) -> None:
    tensors = {f"param.{k}": v.detach().contiguous() for k, v in params.items()}
    for i, p in enumerate(params.values()):
        state = opt.state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                tensors[f"opt.{i}.{key}"] = state[key].contiguous()
        if "step" in state:
            tensors[f"opt.{i}.step"] = torch.as_tensor(state["step"], dtype=torch.float64).reshape(1)
    tensors["losses"] = torch.tensor(losses, dtype=torch.float64) if losses else torch.zeros(0, dtype=torch.float64)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    save_file(tensors, str(tmp))
    tmp.replace(path)
    meta_tmp = path.with_name(f".{CHECKPOINT_META}.tmp-{os.getpid()}")
    meta_tmp.write_text(json.dumps({"step": step}))
    meta_tmp.replace(path.with_name(CHECKPOINT_META))


def _load(path: Path, params: dict[str, torch.nn.Parameter], opt: torch.optim.Optimizer) -> tuple[int, list[float]]:
    tensors = load_file(str(path))
    step = json.loads(path.with_name(CHECKPOINT_META).read_text())["step"]
    with torch.no_grad():
        for k, p in params.items():
            p.copy_(tensors[f"param.{k}"])
    for i, p in enumerate(params.values()):
        if f"opt.{i}.exp_avg" in tensors:
            opt.state[p] = {"step": tensors[f"opt.{i}.step"].reshape(()).clone().float(),
                            "exp_avg": tensors[f"opt.{i}.exp_avg"].clone(),
                            "exp_avg_sq": tensors[f"opt.{i}.exp_avg_sq"].clone()}
    return step, tensors["losses"].tolist()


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
    checkpoint_dir = Path(checkpoint_dir)
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    params = {n: p for n, p in model.named_parameters() if p.requires_grad}
    opt = torch.optim.AdamW(params.values(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, losses = 0, []
    ckpt = checkpoint_dir / CHECKPOINT
    if ckpt.exists() and (checkpoint_dir / CHECKPOINT_META).exists():
        start, losses = _load(ckpt, params, opt)
        if log:
            log(f"resumed from step {start} ({ckpt})")
    model.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.steps), desc="editor training", disable=not progress, initial=start, total=cfg.steps)
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        batch = sample_batch(rng, cfg.batch_size)
        tokens, pooled = text_encoder(batch.prompts)
        for group in opt.param_groups:
            group["lr"] = cfg.lr * min(1.0, (step + 1) / max(cfg.warmup, 1))
        loss = model.loss(to_model_space(batch.target), to_model_space(batch.condition),
                          to_model_space(batch.source), tokens, pooled, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(list(params.values()), cfg.grad_clip)
        opt.step()
        losses.append(loss.item())
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
            _save(ckpt, params, opt, step + 1, losses)
        if log and (step + 1) % max(cfg.checkpoint_every, 1) == 0:
            log(f"step {step + 1}/{cfg.steps}: loss {np.mean(losses[-cfg.checkpoint_every:]):.4f}")
        if on_step:
            on_step(step + 1)
    model.eval()
    return {"losses": losses, "seconds": time.perf_counter() - t0, "resumed_from": start,
            "config": asdict(cfg)}
