"""Rectified flow shared by the CPU models (kontext-tiny's editor, wan-tiny's video model): the
training path and timestep law, and Euler sampling with diffusers' flow-matching scheduler,
optionally started from a given image noised to ``strength`` (SDEdit).

x_t = (1 - t) x0 + t noise; the models predict x0, and the velocity the scheduler integrates is
(x_t - x0) / t.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from diffusers import FlowMatchEulerDiscreteScheduler


def training_times(batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Logit-normal flow times (SD3/FLUX training practice): most weight on mid noise levels."""
    return torch.sigmoid(torch.randn(batch, generator=generator))


def noised(x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The point at flow time ``t`` (one per sample) on the straight path from ``x0`` to ``noise``."""
    tt = t.view(-1, *([1] * (x0.dim() - 1)))
    return (1 - tt) * x0 + tt * noise


def euler_sample(predict_x0: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor,
                 num_steps: int, init: torch.Tensor | None = None, strength: float = 1.0) -> torch.Tensor:
    """Integrate the flow from ``noise`` (t = 1) to t = 0 in ``num_steps`` Euler steps; ``predict_x0(x, t)``
    is the model. With ``init`` and ``strength`` < 1 the flow starts from ``init`` noised to t = strength
    and runs only that part of the schedule, ``round(num_steps * strength)`` steps (at least one)."""
    if not 0.0 < strength <= 1.0:
        raise ValueError(f"strength must be in (0, 1], got {strength}")
    scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=1.0)
    x = noise
    if init is not None and strength < 1.0:
        steps = max(1, round(num_steps * strength))
        scheduler.set_timesteps(sigmas=np.linspace(strength, strength / steps, steps).tolist())
        x = (1 - strength) * init + strength * x
    else:
        scheduler.set_timesteps(num_steps)
    for timestep in scheduler.timesteps:
        sigma = timestep / 1000.0
        x0 = predict_x0(x, torch.full((x.shape[0],), float(sigma)))
        velocity = (x - x0) / max(float(sigma), 1e-4)
        x = scheduler.step(velocity, timestep, x, return_dict=False)[0]
    return x
