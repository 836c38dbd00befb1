"""Resumable-training checkpoints in safetensors (never pickle): trainable parameters, AdamW's
moments and step, the loss history; written to a temp file and renamed so a kill never leaves a
half-written checkpoint."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

CHECKPOINT = "checkpoint.safetensors"
CHECKPOINT_META = "checkpoint.json"


def save_checkpoint(path: Path, params: dict[str, torch.nn.Parameter], opt: torch.optim.Optimizer, step: int,
                    losses: list[float], meta: dict | None = None,
                    extra_tensors: dict[str, torch.Tensor] | None = None) -> None:
    """``meta``: small JSON facts stored beside the step (e.g. training seconds so far);
    ``extra_tensors``: more state to resume (e.g. an EMA of the weights), read back with
    :func:`checkpoint_tensors`."""
    tensors = {f"param.{k}": v.detach().contiguous() for k, v in params.items()}
    tensors |= {f"extra.{k}": v.detach().contiguous() for k, v in (extra_tensors or {}).items()}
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
    meta_tmp.write_text(json.dumps({**(meta or {}), "step": step}))
    meta_tmp.replace(path.with_name(CHECKPOINT_META))


def load_checkpoint(path: Path, params: dict[str, torch.nn.Parameter],
                    opt: torch.optim.Optimizer) -> tuple[int, list[float]]:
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


def checkpoint_tensors(path: Path, prefix: str = "extra.") -> dict[str, torch.Tensor]:
    """The tensors of checkpoint file ``path`` whose names start with ``prefix``, prefix removed
    (``"extra."``: what ``save_checkpoint(extra_tensors=)`` stored; ``"param."``: the raw weights)."""
    return {k[len(prefix):]: v for k, v in load_file(str(path)).items() if k.startswith(prefix)}


def checkpoint_meta(checkpoint_dir: Path) -> dict:
    """The JSON facts of the checkpoint in ``checkpoint_dir`` ({} when there is none)."""
    path = Path(checkpoint_dir) / CHECKPOINT_META
    return json.loads(path.read_text()) if path.exists() else {}


def resume(checkpoint_dir: Path, params: dict[str, torch.nn.Parameter], opt: torch.optim.Optimizer,
           log=None) -> tuple[Path, int, list[float]]:
    """(checkpoint path, step to start from, losses so far): restores ``params`` and ``opt`` from
    ``checkpoint_dir`` when a complete checkpoint is there, else starts at step 0."""
    checkpoint_dir = Path(checkpoint_dir)
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    ckpt = checkpoint_dir / CHECKPOINT
    if not (ckpt.exists() and (checkpoint_dir / CHECKPOINT_META).exists()):
        return ckpt, 0, []
    start, losses = load_checkpoint(ckpt, params, opt)
    if log:
        log(f"resumed from step {start} ({ckpt})")
    return ckpt, start, losses


def optimizer_step(loss: torch.Tensor, params: dict[str, torch.nn.Parameter], opt: torch.optim.Optimizer,
                   lr: float, grad_clip: float) -> float:
    """One clipped AdamW step at learning rate ``lr``; returns the loss value. Shared by the planner's
    and the predictor's resumable loops so both follow the same update rule."""
    for group in opt.param_groups:
        group["lr"] = lr
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(list(params.values()), grad_clip)
    opt.step()
    return loss.item()
