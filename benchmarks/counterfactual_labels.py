"""Benchmark: do counterfactual frames show the gripper state their label and cue colour say?

The planner's other-state exemplars are the only thing a cue of the other colour retrieves, and the
task-state probe trains on every counterfactual frame with its commanded state as the label, so a frame
whose fingers show the other state teaches both the wrong colour. This re-simulates the first
``--episodes`` training episodes of each task in a materialised store, every training transition once with
``--flip`` of the end states flipped (``sweet_pipeline.sim.counterfactual``, the asset's drive), and counts
the frames whose finger opening (from the simulator, closed below the probe's ``CLOSED_WIDTH``) disagrees
with the label. Nothing is written to the store. The ``counterfactual_exemplars`` asset records the same
count for its own exemplars (``showing_their_label``; asset check ``counterfactual_frames_show_their_label``).

    SWEET_HOME=.sweet python -m benchmarks.counterfactual_labels --tasks lift,can,square --episodes 8

Before the end state was commanded on a stall (counterfactual-exemplars-4) Can showed the other state in 14
of 24 such frames (docs/BENCHMARKS.md, thirtieth session). It simulates: ~1-2 s a Can transition.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", default=None, help="artifact store root (default $SWEET_HOME, else ./.sweet)")
    p.add_argument("--tasks", default="lift,can,square", help="comma-separated simulated tasks (default all three)")
    p.add_argument("--episodes", type=int, default=8, help="training episodes re-simulated per task (default 8)")
    p.add_argument("--flip", type=float, default=0.5,
                   help="share of samples whose end gripper state is flipped (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the offsets and flips (default 0)")
    p.add_argument("--settle-steps", type=int, default=None,
                   help="steps the end gripper state is held before the frame (default: the asset's, "
                   "CounterfactualConfig.settle_steps)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)

    from resources import ArtifactStore
    from resources.artifacts import camera_matrix_of, load_task_data
    from sweet_pipeline.evaluation.probe import CLOSED_WIDTH
    from sweet_pipeline.paths import sweet_home
    from sweet_pipeline.sim.counterfactual import CounterfactualConfig, counterfactual_triplets, label_agreement
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    store = ArtifactStore(root=args.store or str(sweet_home()))
    settle = {} if args.settle_steps is None else {"settle_steps": args.settle_steps}
    rows = {}
    for task in args.tasks.split(","):
        episodes, annotations, meta = load_task_data(store, task)
        camera = camera_matrix_of(meta)
        if camera is None or not all(e.simulated for e in episodes):
            raise SystemExit(f"{task}: recorded episodes have no simulator state to re-simulate")
        train = [e for e in episodes if e.meta.get("split", "train") == "train"][: args.episodes]
        sim = make_env(get_task_spec(task), meta["image_size"])
        started = time.perf_counter()
        try:
            arrays, _ = counterfactual_triplets(sim, train, annotations, camera,
                                                CounterfactualConfig(flip_fraction=args.flip, seed=args.seed,
                                                                     **settle))
        finally:
            sim.close()
        row = {**label_agreement(arrays, CLOSED_WIDTH), "episodes": len(train),
               "settle_steps": settle.get("settle_steps", CounterfactualConfig.settle_steps),
               "seconds": round(time.perf_counter() - started, 1),
               # the openings of the frames showing the other state: still moving, or held by the object
               "other_state_openings_m": [round(float(w), 4) for w, c in zip(arrays["target_finger_opening"],
                                                                            arrays["target_closed"])
                                          if (w < CLOSED_WIDTH) != (c > 0.5)]}
        rows[task] = row
        print(f"{task:7s} {row['frames'] - row['showing_their_label']}/{row['frames']} frames show the other state "
              f"from their label (labelled closed, open: {row['labelled_closed_showing_open']}; labelled open, "
              f"closed: {row['labelled_open_showing_closed']}; openings {row['other_state_openings_m']} m) | "
              f"{row['seconds']:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
