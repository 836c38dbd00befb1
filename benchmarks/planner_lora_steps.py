"""Benchmark: does a longer planner LoRA make better held-out keyframes? (issue #3)

Trains the planner LoRA on top of the materialised base editor exactly as the ``planner_lora`` asset
does (same samplers, arrow dropout, seed, learning rate, batch; a run's first N steps are the asset's
N-step run), and at each listed step scores the single-step edits (with the cue) of every task's
held-out transitions: MSE / PSNR / SSIM and the task-state probe's errors, beside identity.

    python -m benchmarks.planner_lora_steps --out /tmp/lora_steps --lora-steps 250,500,1000,1500
    python -m benchmarks.planner_lora_steps --out /tmp/rebalanced --base-steps 350 --lora-steps 250,600
    python -m benchmarks.planner_lora_steps --out /tmp/aware --lora-steps 250 --retrieval-strength 0.3 \
        --retrieval-fraction 0.5   # retrieval-aware LoRA, scored with retrieval-initialised edits

``--base-steps N`` first trains a fresh base editor for N steps, as the ``planner_base`` asset does
(the materialised base's configuration, frame pairs of every task's training episodes, lr 1e-3, the
asset's seed), instead of loading the materialised one: a way to compare splits of the same training
budget between base and LoRA.

Resumable (checkpoints under --out); the table is printed and written to <out>/lora_steps.json. At
each listed step the LoRA is saved to <out>/lora-<step>/ (loadable with ``sweet plan --lora``) and
<out>/edits-<step>.png shows two held-out edits per task (source | truth | edit).
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta
from sweet_pipeline.evaluation.keyframe_eval import metric_rows
from sweet_pipeline.evaluation.probe import load_probe, transition_truth
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.keyframes.triplets import load_triplets
from sweet_pipeline.paths import artifact_dir
from sweet_pipeline.planner.base import ArrowCue
from sweet_pipeline.planner.data import FramePairSampler, MixedSampler, TransitionSampler
from sweet_pipeline.planner.exemplars import ExemplarBank
from sweet_pipeline.planner.kontext_tiny import KontextTiny, KontextTinyConfig
from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import (
    CONFIG,
    KontextTinyPlanner,
    add_lora,
    load_base,
    save_lora,
)
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import TrainConfig, train_editor
from sweet_pipeline.tasks import TASK_NAMES


class HeldOut:
    """One task's held-out transitions with the truth the metrics need."""

    def __init__(self, task: str, home: str | None) -> None:
        self.task = task
        arrays, infos = load_triplets(artifact_dir("arrow_frames", task, home))
        self.held = [k for k, i in enumerate(infos) if i.split == "heldout"]
        self.source, self.target = arrays["source_frames"][self.held], arrays["target_frames"][self.held]
        self.prompts = [infos[k].prompt for k in self.held]
        self.cues = [ArrowCue.of_transition(infos[k]) for k in self.held]
        root = artifact_dir("raw_episodes", task, home) / "dataset"
        meta = read_sweet_meta(root)
        self.size = meta["image_size"]
        truth = transition_truth(read_episodes(root, task, with_images=False), [infos[k] for k in self.held],
                                 np.asarray(meta["camera_matrix"]), self.size)
        self.points, self.closed = truth["end_points"], truth["end_closed"]
        self.probe = load_probe(artifact_dir("task_state_probe", task, home))

    def score(self, planner: KontextTinyPlanner, seed: int) -> tuple[list[dict], np.ndarray]:
        """Metric rows (planner with the cue, identity) and a picture of the first two edits."""
        edits = planner.edit_batch(self.source, self.prompts, self.cues, seed=seed)
        rows = metric_rows({"kontext-tiny+arrow": edits, "identity": self.source}, self.target, self.points,
                           self.closed, self.probe, self.size, task=self.task)
        picture = np.concatenate([np.concatenate([self.source[k], self.target[k], edits[k]], axis=1)
                                  for k in range(min(2, len(edits)))])
        return rows, picture


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--home", default=None, help="SWEET_HOME of the materialised run (default $SWEET_HOME)")
    p.add_argument("--out", required=True, help="directory for checkpoints and lora_steps.json")
    p.add_argument("--lora-steps", default="250,500,1000,1500",
                   help="comma-separated steps at which to score the LoRA (the largest is the run's length)")
    p.add_argument("--base-steps", type=int, default=0,
                   help="train a fresh base editor for this many steps first (default 0: the materialised base)")
    p.add_argument("--lr", type=float, default=1e-3, help="LoRA learning rate (default 1e-3, the cpu profile's)")
    p.add_argument("--batch-size", type=int, default=16, help="batch size (default 16, the cpu profile's)")
    p.add_argument("--arrow-dropout", type=float, default=0.5, help="cue dropout probability (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="planner_seed (the LoRA trains with seed + 1, as the asset)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--retrieval-strength", type=float, default=0.0, help="score edits started from the nearest "
                   "same-prompt training keyframe noised to this flow time (default 0: from pure noise)")
    p.add_argument("--retrieval-fraction", type=float, default=0.0, help="retrieval-aware LoRA training: this "
                   "fraction of samples start their flow from the transition's leave-one-episode-out retrieved "
                   "keyframe at t < --retrieval-strength (default 0: the asset's training)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    marks = sorted(int(x) for x in args.lora_steps.split(","))

    text = MiniLMTextEncoder(max_tokens=KontextTinyConfig().text_tokens)
    if args.base_steps:
        # the materialised base's configuration (the profile's), freshly initialised
        base_config = artifact_dir("planner_base", None, args.home) / CONFIG
        model = KontextTiny(KontextTinyConfig(**json.loads(base_config.read_text())))
        pairs = []
        for task in TASK_NAMES:
            root = artifact_dir("raw_episodes", task, args.home) / "dataset"
            annotations_file = artifact_dir("keyframe_annotations", task, args.home) / "annotations.json"
            _, annotations = load_annotations(annotations_file)
            pairs.append(FramePairSampler(read_episodes(root, task), annotations,
                                          np.asarray(read_sweet_meta(root)["camera_matrix"]),
                                          arrow_dropout=args.arrow_dropout))
        t0 = time.perf_counter()
        train_editor(model, MixedSampler(pairs).sample, text,
                     TrainConfig(steps=args.base_steps, batch_size=args.batch_size, lr=1e-3, seed=args.seed,
                                 checkpoint_every=50), out / "base_checkpoints", log=print)
        print(f"base editor: {args.base_steps} steps in {time.perf_counter() - t0:.0f} s", flush=True)
    else:
        model = load_base(artifact_dir("planner_base", None, args.home))
    add_lora(model)
    triplets = [load_triplets(artifact_dir("arrow_frames", t, args.home)) for t in TASK_NAMES]
    sampler = MixedSampler([TransitionSampler(*t, arrow_dropout=args.arrow_dropout,
                                              retrieval_fraction=args.retrieval_fraction,
                                              retrieval_strength=args.retrieval_strength) for t in triplets])
    bank = ExemplarBank.concatenate([ExemplarBank.from_transitions(*t) for t in triplets])
    if args.retrieval_fraction and not args.retrieval_strength:
        p.error("--retrieval-fraction trains for retrieval-initialised edits: give --retrieval-strength too")
    held = [HeldOut(t, args.home) for t in TASK_NAMES]
    t_start = time.perf_counter()  # train_seconds count from this process's start (a resume restarts them)
    results_file = out / "lora_steps.json"
    results = json.loads(results_file.read_text()) if results_file.exists() else []
    done = {r["lora_steps"] for r in results}

    def score(step: int) -> None:
        if step not in marks or step in done:
            return
        planner = KontextTinyPlanner(model, text, exemplars=bank, retrieval_strength=args.retrieval_strength)
        pictures = []
        for h in held:
            rows, picture = h.score(planner, args.seed)
            pictures.append(picture)
            for r in rows:
                results.append({"lora_steps": step, "train_seconds": round(time.perf_counter() - t_start, 1), **r})
                print(f"step {step:>5} {r['task']:<7} {r['method']:<19} SSIM {r['ssim']:.4f} PSNR {r['psnr']:.2f} "
                      f"gripper {r['gripper_px']:.1f} px object {r['object_px']:.1f} px", flush=True)
        cv2.imwrite(str(out / f"edits-{step}.png"), np.concatenate(pictures)[:, :, ::-1])
        (out / f"lora-{step}").mkdir(exist_ok=True)
        save_lora(model, out / f"lora-{step}")
        tmp = results_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.rename(results_file)
        model.train()

    cfg = TrainConfig(steps=marks[-1], batch_size=args.batch_size, lr=args.lr, seed=args.seed + 1, warmup=20,
                      checkpoint_every=50)
    train_editor(model, sampler.sample, text, cfg, out / "checkpoints", log=print, on_step=score)


if __name__ == "__main__":
    main()
