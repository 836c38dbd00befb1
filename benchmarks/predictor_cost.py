"""Benchmark: what one training step of a profile's predictor costs on this machine (parameters,
seconds per step on synthetic batches of the profile's batch size and image side), and what the
profile's training length would take at that rate. No data or store needed.

    python -m benchmarks.predictor_cost --profile paper     # the 20k-step paper predictor on this CPU
    python -m benchmarks.predictor_cost --profile cpu --steps 10
    python -m benchmarks.predictor_cost --profile cpu --backbone-stages 4 --image-size 128   # other sizes
"""

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from resources import load_profile
from sweet_pipeline.data.schema import ACTION_DIM, STATE_NAMES
from sweet_pipeline.predictor.configuration_goal_diffusion import ACTION, CURRENT_IMAGE, GOAL_IMAGE, STATE
from sweet_pipeline.predictor.modeling_goal_diffusion import build_policy


def _unit_stats(shape: tuple[int, ...]) -> dict[str, torch.Tensor]:
    # timing only: normalisation statistics do not change the cost of a step
    return {"mean": torch.zeros(shape), "std": torch.ones(shape), "min": -torch.ones(shape), "max": torch.ones(shape)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="paper", help="profile whose predictor is timed (default paper)")
    p.add_argument("--steps", type=int, default=4, help="training steps timed; the first is reported apart "
                   "as warm-up (default 4)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--image-size", type=int, default=None, help="image side instead of the profile's")
    p.add_argument("--backbone-stages", type=int, default=None,
                   help="ResNet stages kept instead of the profile's (4 = the whole ResNet-18, 3 drops layer4)")
    args = p.parse_args()
    if args.steps < 2:
        p.error("--steps must be at least 2 (the first is warm-up)")
    torch.set_num_threads(args.threads)
    cfg = load_profile(args.profile)
    s, training = cfg.predictor.build(), cfg.predictor_training.build()
    overrides = {k: v for k, v in (("image_size", args.image_size), ("backbone_stages", args.backbone_stages))
                 if v is not None}
    s = replace(s, **overrides)  # re-validated by PredictorSettings
    image = (3, 1, 1)
    stats = {STATE: _unit_stats((len(STATE_NAMES),)), ACTION: _unit_stats((ACTION_DIM,)),
             CURRENT_IMAGE: _unit_stats(image), GOAL_IMAGE: _unit_stats(image)}
    policy, _, _ = build_policy(s, stats)
    b, side = training.batch_size, s.image_size
    batch = {CURRENT_IMAGE: torch.rand(b, s.n_obs_steps, 3, side, side),
             GOAL_IMAGE: torch.rand(b, s.n_obs_steps, 3, side, side),
             STATE: torch.randn(b, s.n_obs_steps, len(STATE_NAMES)), ACTION: torch.randn(b, s.horizon, ACTION_DIM),
             "action_is_pad": torch.zeros(b, s.horizon, dtype=torch.bool)}
    optimiser = torch.optim.AdamW(policy.parameters(), lr=training.lr)
    policy.train()
    seconds = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        optimiser.step()
        optimiser.zero_grad()
        seconds.append(time.perf_counter() - t0)
    per_step = float(np.mean(seconds[1:]))
    print(f"profile {args.profile}: {sum(q.numel() for q in policy.parameters()) / 1e6:.1f} M parameters, "
          f"{side} px, crop {s.crop_ratio}, {s.backbone_stages} backbone stages, B={b}, "
          f"down_dims {tuple(s.down_dims)}, {args.threads} threads: "
          f"warm-up {seconds[0]:.2f} s, then {per_step:.2f} s/step ({min(seconds[1:]):.2f}-{max(seconds[1:]):.2f}); "
          f"{training.steps} steps ~{per_step * training.steps / 3600:.1f} h per predictor")


if __name__ == "__main__":
    main()
