"""Benchmark: held-out keyframe metrics of the materialised planner (from the edited_targets assets)
and planning latency on this machine.

    python -m benchmarks.planner [--home .sweet] [--repeats 5] [--threads 2]
    python -m benchmarks.planner --sampling-steps 1,2,4,8,16 --task lift   # held-out SSIM per Euler steps
    python -m benchmarks.planner --per-subtask   # held-out SSIM of the stored edits per subtask, vs identity
    python -m benchmarks.planner --retrieval-strengths 0.1,0.3,0.5,0.7   # held-out metrics per retrieval strength

Latency: seconds for one 3-keyframe successive plan (batch of one, the model's default steps),
median over repeats after one warm-up.
"""

import argparse
import json
import time

import numpy as np
import torch

from sweet_pipeline.backends import load_planner
from sweet_pipeline.paths import artifact_dir
from sweet_pipeline.planner.base import PlanStep, plan
from sweet_pipeline.tasks import TASK_NAMES, get_task_spec


def sweep_sampling_steps(args) -> None:
    from sweet_pipeline.evaluation.metrics import keyframe_metrics
    from sweet_pipeline.keyframes.triplets import load_triplets
    from sweet_pipeline.planner.base import ArrowCue

    planner = load_planner(artifact_dir("planner_base", None, args.home), artifact_dir("planner_lora", None, args.home))
    arrays, infos = load_triplets(artifact_dir("arrow_frames", args.task, args.home))
    ks = [k for k, i in enumerate(infos) if i.split == "heldout"]
    cues = [ArrowCue.of_transition(infos[k]) for k in ks]
    src, tgt = arrays["source_frames"][ks], arrays["target_frames"][ks]
    m = keyframe_metrics(src, tgt)
    print(f"{args.task}, {len(ks)} held-out transitions; identity: SSIM {m['ssim']:.4f} PSNR {m['psnr']:.2f}")
    for n in (int(x) for x in args.sampling_steps.split(",")):
        planner.num_steps = n
        m = keyframe_metrics(planner.edit_batch(src, [infos[k].prompt for k in ks], cues, seed=0), tgt)
        print(f"{n:>3} Euler steps: SSIM {m['ssim']:.4f} PSNR {m['psnr']:.2f}")


def sweep_retrieval(args) -> None:
    """Held-out single-step edits (with the cue) of every task at each retrieval strength, beside the
    same editor from pure noise, identity and the retrieved keyframe itself (nearest training keyframe)."""
    from resources import ArtifactStore
    from resources.artifacts import load_held_out

    store = ArtifactStore(root=args.home) if args.home else ArtifactStore()
    planner = load_planner(artifact_dir("planner_base", None, args.home), artifact_dir("planner_lora", None, args.home))
    if getattr(planner, "exemplars", None) is None:
        raise SystemExit("the materialised planner_lora has no exemplar bank (a backend without retrieval, or a "
                         "LoRA from before code version lora-3: re-materialise it)")
    strengths = [float(x) for x in args.retrieval_strengths.split(",")]
    print("| task | method | SSIM | PSNR | gripper px | object px | task-state px |\n|---|---|---|---|---|---|---|")
    for task in TASK_NAMES:
        h, probe = load_held_out(store, task)
        nearest = planner.exemplars.nearest(h.sources, h.prompts)
        predictions = {"identity": h.sources, "nearest training keyframe": nearest}
        for strength in [0.0, *strengths]:
            planner.retrieval_strength = strength
            name = "from noise" if strength == 0 else f"retrieval strength {strength}"
            predictions[name] = h.edits(planner, seed=0)
        for r in h.score(predictions, probe, task=task):
            print(f"| {task} | {r['method']} | {r['ssim']:.4f} | {r['psnr']:.2f} | {r['gripper_px']:.1f} | "
                  f"{r['object_px']:.1f} | {r['task_state_error']:.1f} |", flush=True)


def per_subtask(args) -> None:
    """SSIM of the stored held-out single-step edits (with cue) per subtask, beside identity."""
    from safetensors.numpy import load_file

    from sweet_pipeline.evaluation.metrics import keyframe_metrics
    from sweet_pipeline.keyframes.triplets import load_triplets

    for task in TASK_NAMES:
        arrays, infos = load_triplets(artifact_dir("arrow_frames", task, args.home))
        edits = load_file(str(artifact_dir("edited_targets", task, args.home) / "edits.safetensors"))
        for step in sorted({i.step for i in infos}):
            ks = [k for k, i in enumerate(infos) if i.split == "heldout" and i.step == step]
            planner = keyframe_metrics(edits["single_step_with_arrow"][ks], arrays["target_frames"][ks])["ssim"]
            identity = keyframe_metrics(arrays["source_frames"][ks], arrays["target_frames"][ks])["ssim"]
            print(f"{task} subtask {step}: {len(ks)} held-out edits, SSIM planner {planner:.3f} "
                  f"identity {identity:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", default=None, help="SWEET_HOME of the materialised run (default $SWEET_HOME)")
    parser.add_argument("--repeats", type=int, default=5, help="timed plans (default 5)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--sampling-steps", default=None, help="comma-separated Euler step counts: re-edit the "
                        "held-out transitions of --task with each and print SSIM / PSNR (instead of the tables)")
    parser.add_argument("--per-subtask", action="store_true", help="print held-out SSIM of the stored edits per "
                        "subtask, planner vs identity (instead of the tables)")
    parser.add_argument("--retrieval-strengths", default=None, help="comma-separated retrieval strengths in (0, 1): "
                        "re-edit every task's held-out transitions with each (and from pure noise) and print the "
                        "metrics beside identity and the retrieved keyframe (instead of the tables)")
    parser.add_argument("--task", default="lift", help="task of the --sampling-steps sweep (default lift)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.sampling_steps:
        sweep_sampling_steps(args)
        return
    if args.retrieval_strengths:
        sweep_retrieval(args)
        return
    if args.per_subtask:
        per_subtask(args)
        return

    rows = []
    for task in TASK_NAMES:
        path = artifact_dir("edited_targets", task, args.home) / "metrics.json"
        if path.exists():
            rows += json.loads(path.read_text())
    print("| task | method | n | MSE | PSNR | SSIM | LPIPS | gripper px | object px | task-state px | gripper state |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lp = "n/a" if r["lpips"] is None else f"{r['lpips']:.4f}"
        print(f"| {r['task']} | {r['method']} | {r['n']} | {r['mse']:.4f} | {r['psnr']:.2f} | {r['ssim']:.4f} | {lp} | "
              f"{r['gripper_px']:.2f} | {r['object_px']:.2f} | {r['task_state_error']:.2f} | "
              f"{r['gripper_state_agreement']:.2f} |")

    planner = load_planner(artifact_dir("planner_base", None, args.home), artifact_dir("planner_lora", None, args.home))
    size = planner.model.config.image_size
    spec = get_task_spec("can")
    steps = [PlanStep(spec.subtask_prompt(m)) for m in range(1, 4)]
    o0 = np.random.default_rng(0).integers(0, 255, (size, size, 3), dtype=np.uint8)
    plan(planner, o0, steps)  # warm-up (text encodings cached, kernels loaded)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        plan(planner, o0, steps)
        times.append(time.perf_counter() - t0)
    print(f"\nlatency: {np.median(times):.3f} s per 3-keyframe plan at {size} px "
          f"({planner.num_steps} steps per edit, {args.threads} threads, CPU), min {min(times):.3f} s")


if __name__ == "__main__":
    main()
