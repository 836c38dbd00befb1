"""Benchmark: can the task-state probe read the fingers? (issue #19's colour bar)

The colour half of a cue is scored by the probe's open/closed reading of an edit, so a probe that reads
the context instead of the fingers makes the colour row meaningless. This trains the probe as the
``task_state_probe`` asset does (real training frames plus the task's counterfactual exemplars) on a
materialised store, once without and once with finger-swapped pairs (``sweet_pipeline.sim.finger_swaps``:
a training frame and the same simulator state with the fingers set to the other end), and scores each
on five sets: real held-out frames; those of them whose fingers show the commanded state (settled: the
label is the command, and for ~6-8 frames after each switch the fingers are still moving); the
counterfactual frames the asset holds back; finger-swapped pairs of held-out frames, where nothing but
the fingers tells open from closed (0.5 = chance); and the held-out transitions' true end keyframes, what
an edit's colour is compared with. Open/closed is the finger reader's (probe-8, ``--finger-crop-px``),
the context logit's beside it.

    SWEET_HOME=.sweet python -m benchmarks.probe_fingers --tasks can,square --arms with

It renders (MUJOCO_GL=egl or osmesa): ~25 ms a swapped frame at 128 px. One training seed a run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def simulated_splits(store, task: str) -> tuple[np.ndarray, int, dict[str, list]]:
    """(camera matrix, image size, {"train": episodes, "heldout": episodes}) of a simulated task in a store;
    exits naming the task where its episodes were recorded (no simulator state to re-render)."""
    from resources.artifacts import camera_matrix_of, load_dataset_meta, load_episodes

    meta = load_dataset_meta(store, task)
    camera, size = camera_matrix_of(meta), meta["image_size"]
    episodes = load_episodes(store, task)
    if camera is None or not all(e.simulated for e in episodes):
        raise SystemExit(f"{task}: recorded episodes have no simulator state to swap the fingers of")
    return camera, size, {s: [e for e in episodes if e.meta["split"] == s] for s in ("train", "heldout")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", default=None, help="artifact store root (default $SWEET_HOME, else ./.sweet)")
    p.add_argument("--tasks", default="can", help="comma-separated simulated tasks (default can)")
    p.add_argument("--pairs-per-episode", type=int, default=32,
                   help="training frames swapped per training episode (default 32)")
    p.add_argument("--heldout-pairs-per-episode", type=int, default=16,
                   help="held-out frames swapped per held-out episode, for the pairs score (default 16)")
    p.add_argument("--pair-fraction", type=float, default=0.25,
                   help="share of each training batch from whole pairs (default 0.25)")
    p.add_argument("--input-size", type=int, default=80,
                   help="side the probe reads frames at, as probe_input_size (default 80, the cpu profile's)")
    p.add_argument("--steps", type=int, default=1200, help="probe training steps (default 1200, as the asset)")
    p.add_argument("--arms", default="without,with", help="comma-separated arms: without and/or with pairs")
    p.add_argument("--closed-labels", choices=("command", "settled"), default="command",
                   help="open/closed labels of the real training frames: the gripper command on every frame (as "
                   "the asset), or only on frames whose fingers show it, the rest teaching positions only "
                   "(default command)")
    p.add_argument("--seed", type=int, default=0, help="probe training seed (default 0)")
    p.add_argument("--finger-crop-px", type=int, default=32,
                   help="crop side of the probe's finger reader, as probe_finger_crop_px (default 32, the asset's "
                   "probe-8); 0 = none, open/closed from the context logit (probe-7)")
    p.add_argument("--finger-jitter-px", type=float, default=2.0,
                   help="jitter of the finger reader's crop centre in training, pixels (default 2)")
    p.add_argument("--finger-steps", type=int, default=3000,
                   help="finger reader training steps, as probe_finger_steps (default 3000)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)

    import torch

    from resources import ArtifactStore
    from resources.artifacts import counterfactual_count, displaced_frames, load_task_data
    from sweet_pipeline.evaluation.probe import (
        CLOSED_WIDTH,
        ProbeConfig,
        finger_reader_frames,
        fingers_show_command,
        probe_labels,
        task_state_error,
        train_probe,
        transition_truth,
    )
    from sweet_pipeline.paths import sweet_home
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.sim.finger_swaps import finger_swap_pairs
    from sweet_pipeline.tasks import get_task_spec

    torch.set_num_threads(args.threads)
    store = ArtifactStore(root=args.store or str(sweet_home()))
    rows = {}
    for task in args.tasks.split(","):
        camera, size, split = simulated_splits(store, task)
        sim = make_env(get_task_spec(task), size)
        t0 = time.perf_counter()
        train_pairs = finger_swap_pairs(sim, split["train"], args.pairs_per_episode, camera, CLOSED_WIDTH, seed=0)
        held_pairs = finger_swap_pairs(sim, split["heldout"], args.heldout_pairs_per_episode, camera, CLOSED_WIDTH,
                                       seed=1)
        render_s = time.perf_counter() - t0
        sim.close()

        def stack(eps, camera=camera, size=size):
            labels = [probe_labels(e, camera, size) for e in eps]
            return (np.concatenate([e.images for e in eps]), np.concatenate([lab["points"] for lab in labels]),
                    np.concatenate([lab["closed"] for lab in labels]))

        real, held = stack(split["train"]), stack(split["heldout"])
        settled_train = np.concatenate([fingers_show_command(e) for e in split["train"]])
        if args.closed_labels == "settled":
            real = (real[0], real[1], np.where(settled_train, real[2], np.nan).astype(np.float32))
        reader_train = np.concatenate([finger_reader_frames(e) for e in split["train"]])  # the asset's
        # the held-out transitions' end keyframes: what an edit's colour is compared with (all settled)
        _, annotations, _ = load_task_data(store, task)
        by_index = {e.meta["episode_index"]: e for e in split["heldout"]}
        ends = [SimpleNamespace(episode_index=a.episode_index, start_frame=t.start_frame, end_frame=t.end_frame)
                for a in annotations if a.episode_index in by_index for t in a.transitions]
        truth = transition_truth(split["heldout"], ends, camera, size)
        keyframes = (np.stack([by_index[t.episode_index].images[t.end_frame] for t in ends]), truth["end_points"],
                     truth["end_closed"])
        # the label is the command, so a pure finger reader cannot score above the settled share on all frames
        settled = np.concatenate([fingers_show_command(e) for e in split["heldout"]])
        displaced_train = displaced_check = None
        if counterfactual_count(store, task):
            frames, check = displaced_frames(store, task)
            displaced_train = tuple(a[~check] for a in frames)
            displaced_check = tuple(a[check] for a in frames) if check.any() else None
        for arm in args.arms.split(","):
            if arm not in ("without", "with"):
                raise SystemExit(f"--arms: {arm!r} is neither 'without' nor 'with'")
            cfg = ProbeConfig(image_size=size, input_size=args.input_size, steps=args.steps, seed=args.seed,
                              finger_pair_fraction=args.pair_fraction if arm == "with" else 0.0,
                              finger_crop_px=args.finger_crop_px or None, finger_steps=args.finger_steps,
                              finger_jitter_px=args.finger_jitter_px)
            t0 = time.perf_counter()
            model, _ = train_probe(*real, cfg, progress=True, displaced=displaced_train,
                                   finger_pairs=(train_pairs["frames"], train_pairs["points"], train_pairs["closed"])
                                   if arm == "with" else None, settled=reader_train)
            row = {"train_s": time.perf_counter() - t0, "render_s": render_s, "input_size": args.input_size,
                   "finger_crop_px": args.finger_crop_px, "finger_jitter_px": args.finger_jitter_px,
                   "closed_labels": args.closed_labels, "seed": args.seed, "steps": args.steps,
                   "pairs_train_frames": len(train_pairs["frames"]), "pairs_heldout_frames": len(held_pairs["frames"]),
                   "real_heldout": task_state_error(model, *held, size),
                   "settled_heldout": {**task_state_error(model, *(a[settled] for a in held), size),
                                       "frames": int(settled.sum()), "share": float(settled.mean())},
                   "pairs_heldout": task_state_error(model, held_pairs["frames"], held_pairs["points"],
                                                     held_pairs["closed"], size),
                   "true_keyframes": {**task_state_error(model, *keyframes, size), "frames": len(ends)}}
            if displaced_check is not None:
                row["displaced_heldback"] = {**task_state_error(model, *displaced_check, size),
                                             "frames": len(displaced_check[0])}
            rows[f"{task}/{arm}"] = row
            print(f"{task:7s} {arm:7s} pairs | " + " | ".join(
                f"{name}: gripper {row[name]['gripper_px']:.2f} px, "
                f"open/closed {row[name]['gripper_state_agreement']:.3f} "
                f"(context {row[name]['context_state_agreement']:.3f})"
                for name in ("real_heldout", "settled_heldout", "displaced_heldback", "pairs_heldout",
                             "true_keyframes") if name in row)
                + f" | {row['train_s']:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
