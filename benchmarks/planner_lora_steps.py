"""Benchmark: does a longer planner LoRA make better held-out keyframes? (issue #3)

Trains the planner LoRA on top of the materialised base editor exactly as the ``planner_lora`` asset
does (same samplers, arrow dropout, seed, learning rate, batch; a run's first N steps are the asset's
N-step run), and at each listed step scores the single-step edits (with the cue) of every task's
held-out transitions: MSE / PSNR / SSIM and the task-state probe's errors, beside identity.

    python -m benchmarks.planner_lora_steps --out /tmp/lora_steps --lora-steps 250,500,1000,1500
    python -m benchmarks.planner_lora_steps --out /tmp/rebalanced --base-steps 350 --lora-steps 250,600
    python -m benchmarks.planner_lora_steps --out /tmp/aware --lora-steps 250 --retrieval-strength 0.3 \
        --retrieval-fraction 0.5   # retrieval-aware LoRA, scored with retrieval-initialised edits
    python -m benchmarks.planner_lora_steps --out /tmp/cf --lora-steps 500 --retrieval-strength 0.3 \
        --retrieval-fraction 0.5 --cue-retrieval-px 0.5 --counterfactuals 1   # + counterfactual keyframes

``--base-steps N`` first trains a fresh base editor for N steps, as the ``planner_base`` asset does
(the profile's backend and settings, frame pairs of every task's training episodes, lr 1e-3, the
asset's seed), instead of loading the materialised one: a way to compare splits of the same training
budget between base and LoRA. Every model is built, trained and loaded through the backend registry
(``sweet_pipeline.backends``): the backend is the one that wrote the materialised planner_base, or
the profile's with ``--base-steps``.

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

from resources import ArtifactStore, load_profile
from resources.artifacts import (
    load_dataset_meta,
    load_episodes,
    load_held_out,
    load_task_annotations,
    load_task_triplets,
    planner_dirs,
)
from sweet_pipeline.backends import load_planner, make_backend, stored_backend
from sweet_pipeline.keyframes.triplets import COUNTERFACTUAL_SPLIT
from sweet_pipeline.planner.data import FramePairSampler, MixedSampler, TransitionSampler
from sweet_pipeline.planner.exemplars import ExemplarBank
from sweet_pipeline.planner.training import TrainConfig
from sweet_pipeline.tasks import TASK_NAMES


def score_held_out(planner, held_out: dict, seed: int) -> tuple[list[dict], np.ndarray]:
    """Metric rows (planner with the cue, identity) of every task, and a picture of two edits per task."""
    rows, pictures = [], []
    for task, (h, probe) in held_out.items():
        edits = h.edits(planner, seed)
        rows += h.score({f"{planner.name}+arrow": edits, "identity": h.sources}, probe, task=task)
        pictures.append(np.concatenate([np.concatenate([h.sources[k], h.targets[k], edits[k]], axis=1)
                                        for k in range(min(2, len(edits)))]))
    return rows, np.concatenate(pictures)


def counterfactuals_of(store, task: str, out: Path, args) -> tuple:
    """The task's counterfactual keyframes: made once in the simulator, then read from <out>/cf-<task>."""
    from sweet_pipeline.keyframes.triplets import load_triplets, save_triplets
    from sweet_pipeline.sim.counterfactual import CounterfactualConfig, counterfactual_triplets
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    directory = out / f"cf-{task}"
    if (directory / "triplets.json").exists():
        return load_triplets(directory)
    meta = load_dataset_meta(store, task)
    sim = make_env(get_task_spec(task), meta["image_size"])
    t0 = time.perf_counter()
    cfg = CounterfactualConfig(per_transition=args.counterfactuals, flip_fraction=args.counterfactual_flip,
                               max_offset_px=args.counterfactual_max_px, seed=args.seed)
    arrays, infos = counterfactual_triplets(sim, load_episodes(store, task), load_task_annotations(store, task),
                                            np.asarray(meta["camera_matrix"]), cfg)
    sim.close()
    print(f"{task}: {len(infos)} counterfactual keyframes in {time.perf_counter() - t0:.0f} s", flush=True)
    tmp = out / f".cf-{task}.tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    save_triplets(tmp, arrays, infos)
    tmp.rename(directory)
    return arrays, infos


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--home", default=None, help="SWEET_HOME of the materialised run (default $SWEET_HOME)")
    p.add_argument("--out", required=True, help="directory for checkpoints and lora_steps.json")
    p.add_argument("--lora-steps", default="250,500,1000,1500",
                   help="comma-separated steps at which to score the LoRA (the largest is the run's length)")
    p.add_argument("--base-steps", type=int, default=0,
                   help="train a fresh base editor for this many steps first (default 0: the materialised base)")
    p.add_argument("--profile", default=None, help="profile whose planner backend and settings --base-steps "
                   "trains (default $SWEET_PROFILE, else cpu)")
    p.add_argument("--lr", type=float, default=1e-3, help="LoRA learning rate (default 1e-3, the cpu profile's)")
    p.add_argument("--batch-size", type=int, default=16, help="batch size (default 16, the cpu profile's)")
    p.add_argument("--arrow-dropout", type=float, default=0.5, help="cue dropout probability (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="planner_seed (the LoRA trains with seed + 1, as the asset)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--retrieval-strength", type=float, default=0.0, help="score edits started from the nearest "
                   "same-prompt training keyframe noised to this flow time (default 0: from pure noise; "
                   "backends that support retrieval only)")
    p.add_argument("--retrieval-fraction", type=float, default=0.0, help="retrieval-aware LoRA training: this "
                   "fraction of samples start their flow from the transition's leave-one-episode-out retrieved "
                   "keyframe at t < --retrieval-strength (default 0: the asset's training)")
    p.add_argument("--cue-retrieval-px", type=float, default=0.0, help="cue-aware retrieval radius in pixels at the "
                   "planner's side: the retrieval-aware samples' neighbours and the saved planner's retrieval both "
                   "pick by the cue's end point (default 0: by the frame only)")
    p.add_argument("--counterfactuals", type=int, default=0, help="counterfactual keyframes per training "
                   "transition, rendered in the simulator with the gripper sent to a displaced end point "
                   "(sweet_pipeline.sim.counterfactual; cached under --out; default 0: none)")
    p.add_argument("--counterfactual-exemplars", action="store_true", help="put the counterfactual keyframes in "
                   "the exemplar bank too (training neighbours and the saved planner's retrieval): cue-aware "
                   "retrieval then finds keyframes ending where no demonstration ends, and in the other gripper "
                   "state")
    p.add_argument("--counterfactual-flip", type=float, default=0.25, help="fraction of counterfactual keyframes "
                   "ending in the other gripper state (default 0.25)")
    p.add_argument("--counterfactual-max-px", type=float, default=28.0, help="largest displacement of a "
                   "counterfactual end point, pixels at 128 px (default 28)")
    args = p.parse_args()
    if args.cue_retrieval_px and not args.retrieval_strength:
        p.error("--cue-retrieval-px retrieves for retrieval-initialised edits: give --retrieval-strength too")
    if args.retrieval_fraction and not args.retrieval_strength:
        p.error("--retrieval-fraction trains for retrieval-initialised edits: give --retrieval-strength too")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    marks = sorted(int(x) for x in args.lora_steps.split(","))
    store = ArtifactStore(root=args.home) if args.home else ArtifactStore()
    config = load_profile(args.profile)
    base_dir, _ = planner_dirs(store)
    if args.base_steps:
        backend = make_backend("planner", config.planner_backend, config.planner_backend_settings(lora=True))
        pairs = []
        for task in TASK_NAMES:
            pairs.append(FramePairSampler(load_episodes(store, task), load_task_annotations(store, task),
                                          np.asarray(load_dataset_meta(store, task)["camera_matrix"]),
                                          arrow_dropout=args.arrow_dropout))
        t0 = time.perf_counter()
        backend.train_base(MixedSampler(pairs).sample,
                           TrainConfig(steps=args.base_steps, batch_size=args.batch_size, lr=1e-3, seed=args.seed,
                                       checkpoint_every=50), out / "base_checkpoints", log=print)
        print(f"base editor: {args.base_steps} steps in {time.perf_counter() - t0:.0f} s", flush=True)
        base_dir = out / "base"
        base_dir.mkdir(exist_ok=True)
        backend.save_base(base_dir)
    else:
        stored = stored_backend(base_dir, "planner")["backend"]
        backend = make_backend("planner", stored, config.planner_backend_settings(lora=True))
    if args.retrieval_strength and not backend.supports_retrieval:
        p.error(f"--retrieval-strength: backend {backend.name!r} samples every edit from noise")
    triplets = [load_task_triplets(store, t) for t in TASK_NAMES]
    cue_radius = args.cue_retrieval_px / config.planner_image_size
    counterfactuals = [counterfactuals_of(store, t, out, args) if args.counterfactuals else None
                       for t in TASK_NAMES]
    sampler = MixedSampler([TransitionSampler(*t, arrow_dropout=args.arrow_dropout,
                                              retrieval_fraction=args.retrieval_fraction,
                                              retrieval_strength=args.retrieval_strength,
                                              cue_retrieval_radius=cue_radius, counterfactuals=cf,
                                              counterfactual_exemplars=args.counterfactual_exemplars)
                            for t, cf in zip(triplets, counterfactuals)])
    banks = [ExemplarBank.from_transitions(*t) for t in triplets]
    if args.counterfactual_exemplars:
        if not args.counterfactuals:
            p.error("--counterfactual-exemplars needs --counterfactuals N")
        banks += [ExemplarBank.from_transitions(*cf, COUNTERFACTUAL_SPLIT) for cf in counterfactuals]
    bank = ExemplarBank.concatenate(banks) if backend.supports_retrieval else None
    held_out = {t: load_held_out(store, t) for t in TASK_NAMES}
    t_start = time.perf_counter()  # train_seconds count from this process's start (a resume restarts them)
    results_file = out / "lora_steps.json"
    results = json.loads(results_file.read_text()) if results_file.exists() else []
    done = {r["lora_steps"] for r in results}

    def score(step: int) -> None:
        if step not in marks or step in done:
            return
        lora_dir = out / f"lora-{step}"
        lora_dir.mkdir(exist_ok=True)
        backend.save_lora(lora_dir, bank, args.retrieval_strength, cue_retrieval_radius=cue_radius)
        planner = load_planner(base_dir, lora_dir, device=config.device, retrieval_strength=args.retrieval_strength)
        rows, picture = score_held_out(planner, held_out, args.seed)
        for r in rows:
            results.append({"lora_steps": step, "train_seconds": round(time.perf_counter() - t_start, 1), **r})
            print(f"step {step:>5} {r['task']:<7} {r['method']:<19} SSIM {r['ssim']:.4f} PSNR {r['psnr']:.2f} "
                  f"gripper {r['gripper_px']:.1f} px object {r['object_px']:.1f} px", flush=True)
        cv2.imwrite(str(out / f"edits-{step}.png"), picture[:, :, ::-1])
        tmp = results_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.rename(results_file)

    cfg = TrainConfig(steps=marks[-1], batch_size=args.batch_size, lr=args.lr, seed=args.seed + 1, warmup=20,
                      checkpoint_every=50)
    backend.train_lora(base_dir, sampler.sample, cfg, out / "checkpoints", log=print, on_step=score)


if __name__ == "__main__":
    main()
