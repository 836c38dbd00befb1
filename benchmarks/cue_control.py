"""Benchmark: does the cue steer the materialised planner? (issue #19)

For every held-out transition of each task, the cue's end point is moved by 8, 16 and 24 px (at
128 px) in 8 directions, kept inside the box where the training keyframes of the same subtask end (grown by
``--margin-px``); the planner edits with each moved cue and the task-state probe reads the gripper from
the edit. Prints the controllability table and writes it as JSON:

    python -m benchmarks.cue_control [--home .sweet] [--tasks lift,can,square] [--out cue_control.json]

Columns: cue-following error (displaced end point -> gripper read from the edit), the same distance for
the language-only edit and for the nearest training keyframe (both ignore the cue: the do-nothing
baselines), the shift response (1 = the plan moves with the cue, 0 = it ignores it), the gripper
error with the true cue, and colour agreement (cue drawn with the other end state; the probe's own
agreement on the true keyframes beside it). The probe's gripper error on real held-out frames is the
resolution of every distance. See ``sweet_pipeline.evaluation.cue_control``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from sweet_pipeline.tasks import TASK_NAMES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", default=None, help="artifact store of a materialised run (default $SWEET_HOME "
                        "or .sweet)")
    parser.add_argument("--tasks", default=",".join(TASK_NAMES), help="comma-separated tasks (default: all)")
    parser.add_argument("--offsets-px", default="8,16,24", help="cue end-point displacements in pixels at 128 px, "
                        "scaled to the held-out frames' side (default 8,16,24)")
    parser.add_argument("--directions", type=int, default=8, help="directions per offset (default 8)")
    parser.add_argument("--margin-px", type=float, default=4.0, help="growth of the workspace box around where the "
                        "same subtask's training keyframes end, in pixels at 128 px (default 4)")
    parser.add_argument("--cue-radius-px", default=None, help="comma-separated cue-aware retrieval radii in "
                        "pixels to compare (0 = retrieval by the frame only; default: the LoRA's stored one); a "
                        "bank saved without end points is rebuilt from the store's training transitions")
    parser.add_argument("--retrieval-strengths", default=None, help="with --cue-radius-px: comma-separated "
                        "retrieval (SDEdit) strengths in (0, 1) to compare (default: the LoRA's stored one)")
    parser.add_argument("--lora", default=None, help="a planner LoRA directory to score instead of the store's "
                        "planner_lora (e.g. benchmarks.planner_lora_steps' <out>/lora-<step>), on the store's base "
                        "editor, held-out transitions and probe")
    parser.add_argument("--keep-gripper-px", default=None, help="comma-separated windows (px) in which the edit keeps "
                        "the keyframe retrieved for the cue around its end (planner_keep_gripper_px; 0 = off), each "
                        "scored on the stored LoRA instead of its own setting (default: the stored setting)")
    parser.add_argument("--keep-window-on", default=None, help="with --keep-gripper-px: comma-separated centres of "
                        "the kept window, 'retrieved' (the retrieved exemplar's gripper) and/or 'cue' (the cue's "
                        "end); default: the planner's own")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed of the edits (default 0)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    parser.add_argument("--picture", default=None, help="write example rows (frame with the moved cue, the "
                        "cue-retrieved keyframe, the edit, the language-only edit; a cross at the moved end) of "
                        "the last compared planner as a PNG here")
    args = parser.parse_args(argv)
    if args.directions < 1:
        parser.error("--directions must be >= 1")
    offsets = tuple(float(x) for x in args.offsets_px.split(","))
    if any(o <= 0 for o in offsets):
        parser.error("--offsets-px must be positive")
    torch.set_num_threads(args.threads)

    from resources import ArtifactStore
    from resources.artifacts import exemplar_bank, planner_dirs
    from sweet_pipeline.backends import load_planner

    store = ArtifactStore(root=args.home) if args.home else ArtifactStore()
    base_dir, lora_dir = planner_dirs(store)
    stored = load_planner(base_dir, Path(args.lora) if args.lora else lora_dir)
    planners = {"stored": stored}
    if args.cue_radius_px:
        if getattr(stored, "exemplars", None) is None:
            raise SystemExit(f"{stored.name}: no exemplar bank, so no cue-aware retrieval to compare")
        bank = stored.exemplars
        if bank.end_points is None:
            bank = exemplar_bank(store)
            if bank.prompts != stored.exemplars.prompts or not np.array_equal(bank.targets, stored.exemplars.targets):
                raise SystemExit("the store's training transitions differ from the LoRA's stored bank")
        strengths = [float(x) for x in args.retrieval_strengths.split(",")] if args.retrieval_strengths \
            else [stored.retrieval_strength]
        if any(not 0 < s < 1 for s in strengths):
            parser.error("--retrieval-strengths must lie in (0, 1)")
        planners = {f"cue radius {r:g} px, strength {s:g}": stored.with_cue_retrieval(r / stored.image_size, bank, s)
                    for r in (float(x) for x in args.cue_radius_px.split(",")) for s in strengths}
    if args.keep_gripper_px:
        if not hasattr(stored, "with_kept_gripper"):
            raise SystemExit(f"{stored.name}: no retrieved keyframe to keep")
        centres = args.keep_window_on.split(",") if args.keep_window_on else [None]
        planners = {f"{label}, kept gripper {px:g} px" + (f" on the {on}" if on else ""):
                    planner.with_kept_gripper(px, on) for label, planner in planners.items()
                    for px in (float(x) for x in args.keep_gripper_px.split(",")) for on in centres}
    results, strips = {}, []
    for label, planner in planners.items():
        results[label] = _run(args, store, planner, offsets)
        strips = [r.pop("strip") for r in results[label].values() if "strip" in r]
        _print(label, planner, args.seed, results[label])
    if args.picture and strips:
        import cv2

        width = max(s.shape[1] for s in strips)
        strips = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=255) for s in strips]
        cv2.imwrite(args.picture, np.concatenate(strips)[:, :, ::-1])
    if args.out:
        Path(args.out).write_text(json.dumps({"planner": stored.name, "lora": str(args.lora or lora_dir),
                                              "seed": args.seed, "rows": results}, indent=1))
    return 0


def _run(args, store, planner, offsets) -> dict:
    from resources.artifacts import load_held_out, probe_resolution
    from sweet_pipeline.evaluation.cue_control import task_controllability

    rows = {}
    for task in args.tasks.split(","):
        held_out, probe = load_held_out(store, task)
        if probe is None or held_out.true_points is None:
            raise SystemExit(f"{task}: no task-state probe (recorded data): the gripper cannot be read from edits")
        started = time.perf_counter()
        rows[task] = task_controllability(held_out, planner, probe, seed=args.seed, offsets_px=offsets,
                                          directions=args.directions, margin_px=args.margin_px,
                                          examples=2 if args.picture else 0)
        rows[task] |= probe_resolution(store, task)
        rows[task]["seconds"] = round(time.perf_counter() - started, 1)
        print(f"{task}: {rows[task]['displaced_cues']} displaced cues on {rows[task]['transitions']} transitions, "
              f"{rows[task]['seconds']} s", flush=True)
    return rows


def _print(label: str, planner, seed: int, rows: dict) -> None:
    print(f"\nplanner: {planner.name} ({label}), seed {seed}; px at the held-out side\n")
    print("| task | cue following px | language only px | nearest keyframe px | shift response | gripper px, "
          "true cue | colour agreement (flipped / true cue) | probe on true keyframes | probe gripper px | probe "
          "open/closed on real frames (settled / context readout) | probe gripper px, displaced arms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for task, r in rows.items():
        print(f"| {task} | {r['cue_following_px']:.1f} (median {r['cue_following_median_px']:.1f}) | "
              f"{r['language_only_px']:.1f} | {r['nearest_px']:.1f} | {r['shift_response']:.2f} | "
              f"{r['true_cue_gripper_px']:.1f} | {r['colour_agreement_flipped']:.2f} "
              f"(retrieved {_fmt(r.get('colour_agreement_flipped_retrieved_keyframe'))}) / "
              f"{r['colour_agreement_true_cue']:.2f} | {r['probe_agreement_on_true_keyframes']:.2f} | "
              f"{r['probe_gripper_px_on_real_frames']:.1f} | {_fmt(r.get('probe_state_agreement_on_real_frames'))} "
              f"({_fmt(r.get('probe_state_agreement_on_settled_real_frames'))} / "
              f"{_fmt(r.get('probe_context_state_agreement_on_real_frames'))}) | "
              f"{_fmt(r.get('probe_gripper_px_on_displaced_frames'))} |")
    for task, r in rows.items():
        if r["cue_retrieved_keyframe_px"] is not None:
            split = ""
            if r.get("cue_retrieved_recorded_end_px") is not None:
                split = (f" (the exemplar's recorded end {r['cue_retrieved_recorded_end_px']:.1f} px from the cue's "
                         f"end; the probe reads that keyframe {r['probe_error_on_retrieved_px']:.1f} px from it)")
            print(f"{task}: the cue-retrieved keyframe alone, before the edit: {r['cue_retrieved_keyframe_px']:.1f} px"
                  + split)


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.2f}"


if __name__ == "__main__":
    raise SystemExit(main())
