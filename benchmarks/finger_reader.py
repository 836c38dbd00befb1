"""Benchmark: read open/closed from the fingers, a full-resolution crop around the gripper (issue #19's colour bar).

The task-state probe reads the whole frame area-downsampled to 80 px, where the Panda's fingertips (a ~14 x 3 px
strip under the hand at 128 px, where open and closed differ) are nearly gone; on finger-swapped pairs it tells
open from closed at chance on Can. This trains a small CNN on a ``--crop-px`` crop of the 128 px frame centred
on the gripper's image point (jittered in training), on three sources: real training frames whose fingers show
the commanded state (settled), finger-swapped pairs (``sweet_pipeline.sim.finger_swaps``) and the task's
counterfactual (displaced-arm) frames except the held-back ones; and scores it on real held-out frames (all,
against the command, and settled), the held-back displaced frames and finger-swapped held-out pairs, with the
crop centred on the true gripper point and on the store's probe's read point (what an integrated reader
would get). Nothing is written to the store.

    SWEET_HOME=.sweet python -m benchmarks.finger_reader --tasks can,square --seeds 0,1

It renders the pairs (MUJOCO_GL=egl or osmesa; ~25 ms a frame). ~2-3 min a task and seed at 3,000 steps.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", default=None, help="artifact store root (default $SWEET_HOME, else ./.sweet)")
    p.add_argument("--tasks", default="can,square", help="comma-separated simulated tasks (default can,square)")
    p.add_argument("--seeds", default="0,1", help="comma-separated training seeds (default 0,1)")
    p.add_argument("--steps", type=int, default=3000, help="training steps of 64 crops (default 3000)")
    p.add_argument("--crop-px", type=int, default=32, help="crop side in pixels of the 128 px frame (default 32)")
    p.add_argument("--jitter-px", type=float, default=2.0,
                   help="uniform jitter of the crop centre in training, pixels (default 2: the probe reads real "
                   "grippers 0.5-1.4 px off)")
    p.add_argument("--pairs-per-episode", type=int, default=32,
                   help="training frames swapped per training episode (default 32)")
    p.add_argument("--pair-share", type=float, default=0.5, help="share of each batch from whole pairs (default 0.5)")
    p.add_argument("--displaced-share", type=float, default=0.25,
                   help="share of each batch from displaced-arm frames (default 0.25)")
    p.add_argument("--head", choices=("flat", "pooled"), default="flat",
                   help="flat: a linear layer over the 8 x 8 feature map, which keeps where the fingertips are; "
                   "pooled: global average pooling (one of two Can seeds never found the fingers; default flat)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)

    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    from benchmarks.probe_fingers import simulated_splits
    from resources import ArtifactStore
    from resources.artifacts import displaced_frames
    from sweet_pipeline.evaluation.probe import (
        CLOSED_WIDTH,
        FingerReader,
        finger_reader_frames,
        fingers_show_command,
        gripper_crops,
        load_probe,
        probe_labels,
        read_task_state,
    )
    from sweet_pipeline.paths import sweet_home
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.sim.finger_swaps import finger_swap_pairs
    from sweet_pipeline.tasks import get_task_spec

    torch.set_num_threads(args.threads)
    store = ArtifactStore(root=args.store or str(sweet_home()))
    c = args.crop_px

    def reader() -> nn.Module:  # flat: the probe's own finger reader; pooled: its trunk, globally pooled
        model = FingerReader(c)
        if args.head == "pooled":
            model.net = nn.Sequential(*list(model.net)[:10], nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(64, 1))
        return model

    def tensor(x: np.ndarray):
        return torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255.0

    rows = {}
    for task in args.tasks.split(","):
        camera, size, split = simulated_splits(store, task)
        sim = make_env(get_task_spec(task), size)
        pairs = finger_swap_pairs(sim, split["train"], args.pairs_per_episode, camera, CLOSED_WIDTH, seed=0)
        held_pairs = finger_swap_pairs(sim, split["heldout"], 16, camera, CLOSED_WIDTH, seed=1)
        sim.close()

        def stack(eps, camera=camera, size=size):
            labels = [probe_labels(e, camera, size) for e in eps]
            return (np.concatenate([e.images for e in eps]), np.concatenate([lab["points"][:, 0] for lab in labels]),
                    np.concatenate([lab["closed"] for lab in labels]),
                    np.concatenate([fingers_show_command(e) for e in eps]))

        train_img, train_pts, train_closed, _ = stack(split["train"])
        train_frames = np.concatenate([finger_reader_frames(e) for e in split["train"]])  # as the probe asset does
        train_img, train_pts, train_closed = (a[train_frames] for a in (train_img, train_pts, train_closed))
        held_img, held_pts, held_closed, held_settled = stack(split["heldout"])
        (disp_img, disp_pts, disp_closed), check = displaced_frames(store, task)
        disp_pts = disp_pts[:, 0]
        disp_train = np.flatnonzero(~check)
        probe = load_probe(store.path("task_state_probe", task))
        sets = {"real_heldout": (held_img, held_pts, held_closed),
                "settled_heldout": (held_img[held_settled], held_pts[held_settled], held_closed[held_settled]),
                "displaced_heldback": (disp_img[check], disp_pts[check], disp_closed[check]),
                "pairs_heldout": (held_pairs["frames"], held_pairs["points"][:, 0], held_pairs["closed"])}
        batch = 64
        n_pairs = round(batch * args.pair_share / 2)
        n_disp = round(batch * args.displaced_share) if len(disp_train) else 0
        n_real = batch - 2 * n_pairs - n_disp
        if n_real < 1:
            raise SystemExit("--pair-share and --displaced-share leave no real frames in a batch")
        for seed in (int(s) for s in args.seeds.split(",")):
            rng = np.random.default_rng(seed)
            torch.manual_seed(seed)
            model = reader()
            opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
            sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=args.steps)
            started = time.perf_counter()
            for _ in range(args.steps):
                i = rng.integers(0, len(train_img), n_real)
                k = 2 * rng.integers(0, len(pairs["frames"]) // 2, n_pairs)
                k = np.stack([k, k + 1], 1).ravel()
                j = rng.choice(disp_train, n_disp) if n_disp else np.zeros(0, int)
                img = np.concatenate([train_img[i], pairs["frames"][k], disp_img[j]])
                pts = np.concatenate([train_pts[i], pairs["points"][k][:, 0], disp_pts[j]])
                y = np.concatenate([train_closed[i], pairs["closed"][k], disp_closed[j]]).astype(np.float32)
                x = tensor(gripper_crops(img, pts, c, args.jitter_px, rng))
                x = (x * torch.empty(len(x), 1, 1, 1).uniform_(0.9, 1.1)).clamp(0, 1)  # as the probe's jitter
                loss = F.binary_cross_entropy_with_logits(model(x), torch.from_numpy(y))
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
            model.eval()

            def agreement(img, pts, closed, model=model):
                with torch.no_grad():
                    read = np.concatenate([(model(tensor(gripper_crops(img[a:a + 256], pts[a:a + 256], c))) > 0)
                                           .numpy() for a in range(0, len(img), 256)])
                return float(np.mean(read == (np.asarray(closed) > 0.5)))

            row = {"train_s": round(time.perf_counter() - started, 1), "steps": args.steps, "head": args.head}
            for name, (img, pts, closed) in sets.items():
                row[name] = {"frames": len(img), "at_true_point": agreement(img, pts, closed),
                             "at_probe_point": agreement(img, read_task_state(probe, img)["points"][:, 0], closed)}
            rows[f"{task}/{seed}"] = row
            print(f"{task:7s} seed {seed} | " + " | ".join(
                f"{name}: {row[name]['at_true_point']:.3f} ({row[name]['at_probe_point']:.3f} at the probe's point)"
                for name in sets) + f" | {row['train_s']:.0f} s", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
