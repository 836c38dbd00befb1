"""Benchmark: train one goal-conditioned predictor configuration on a materialised task's training
episodes (Real goals), then measure it offline (action MAE on training / held-out frames) and in
closed loop (held-out seeds, real and generated targets). This is how the cpu profile's predictor
configuration was chosen (docs/BENCHMARKS.md).

    python -m benchmarks.predictor --out /tmp/pred --steps 600 --prediction-type sample --lr 1e-3 \\
        --image-size 64 --trials 20
    python -m benchmarks.predictor --out /tmp/pred --evaluate-only --sampler ddpm   # another sampler

Also: ``--predictor DIR`` evaluates an existing saved predictor (e.g. a materialised one) instead;
``--variant gen|mix`` trains on the materialised mixed_dataset's kept edited goals (its chunk stride)
instead of Real goals, e.g. a longer Mix run than the profile's:

    python -m benchmarks.predictor --out /tmp/mix2000 --variant mix --steps 2000 --trials 50

``--predictor DIR --raw-weights CHECKPOINT_DIR --out OUT`` evaluates a saved predictor with the raw weights
of its training checkpoint instead of their EMA (the EMA ablation without retraining).

``--lora DIR`` / ``--retrieval-strength S`` evaluate with another planner or retrieval setting, e.g. the
materialised Real predictor with plans sampled from pure noise:

    python -m benchmarks.predictor --predictor $SWEET_HOME/artifacts/trained_predictor/lift/real \
        --trials 50 --retrieval-strength 0
"""

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sweet_pipeline.data.lerobot_io import read_episodes
from sweet_pipeline.evaluation.closed_loop import TrialSpec, evaluate
from sweet_pipeline.evaluation.stats import success_table
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.paths import artifact_dir
from sweet_pipeline.predictor.configuration_goal_diffusion import INTERVAL_PADDINGS, PredictorSettings
from sweet_pipeline.predictor.dataset import GoalChunkDataset, observation_frames
from sweet_pipeline.predictor.modeling_goal_diffusion import (
    GoalPolicy,
    PredictorTrainConfig,
    build_policy,
    load_raw_weights,
    save_predictor,
    train_predictor,
)
from sweet_pipeline.sim.rollout import render_wrist_views


def _episodes(task: str, home: str | None, split: str):
    episodes = read_episodes(artifact_dir("raw_episodes", task, home) / "dataset", task)
    _, annotations = load_annotations(artifact_dir("keyframe_annotations", task, home) / "annotations.json")
    by_index = {a.episode_index: a for a in annotations}
    episodes = [e for e in episodes if e.meta["split"] == split]
    return episodes, [by_index[e.meta["episode_index"]] for e in episodes]


def offline_mae(policy: GoalPolicy, episodes, annotations, every: int = 10) -> dict:
    """Mean |predicted - demonstrated| per action dimension over the executed part of chunks."""
    errs, mags = [], []
    for ep, ann in zip(episodes, annotations):
        for tr in ann.transitions:
            for t in range(tr.start_frame, tr.end_frame, every):
                obs_t = observation_frames(t, policy.settings.n_obs_steps)  # as in training
                chunk = policy.predict_chunk(ep.images[obs_t], ep.state[obs_t].astype(np.float32),
                                             ep.images[tr.end_frame], torch.Generator().manual_seed(t),
                                             wrist=ep.wrist_images[obs_t] if ep.wrist_images is not None else None)
                n = min(len(chunk), tr.end_frame - t)
                errs.append(np.abs(chunk[:n] - ep.actions[t:t + n]).mean(0))
                mags.append(np.abs(ep.actions[t:t + n]).mean(0))
    return {"mae": np.mean(errs, 0).round(4).tolist(), "mean_abs_action": np.mean(mags, 0).round(4).tolist()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="lift", help="materialised task (default lift)")
    p.add_argument("--home", default=None, help="SWEET_HOME of the materialised run (default $SWEET_HOME)")
    p.add_argument("--out", default=None, help="where to save the trained predictor (required unless --predictor)")
    p.add_argument("--predictor", default=None, help="evaluate this saved predictor instead of training one")
    p.add_argument("--evaluate-only", action="store_true", help="load <out>/predictor instead of training")
    p.add_argument("--steps", type=int, default=600, help="training steps (default 600)")
    p.add_argument("--batch-size", type=int, default=16, help="batch size (default 16)")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (default 1e-3)")
    p.add_argument("--prediction-type", default="sample", choices=["epsilon", "sample"], help="U-Net target")
    p.add_argument("--image-size", type=int, default=64, help="predictor image side (default 64)")
    p.add_argument("--crop-ratio", type=float, default=0.9,
                   help="random-crop side at training (centre crop at inference) as a fraction of the image "
                        "(default 0.9: lerobot's ratio, the config default and the paper profile's; the cpu "
                        "profile uses 1 = no crop)")
    p.add_argument("--feedback", action="store_true",
                   help="also run generated targets in feedback mode (replan each keyframe from the actual frame)")
    p.add_argument("--goal-resolution", type=int, default=0,
                   help="low-pass goal keyframes to this side before the goal encoder (default 0: full detail)")
    p.add_argument("--backbone-stages", type=int, default=4,
                   help="ResNet stages kept in each image encoder (default 4: lerobot's whole ResNet-18; "
                   "3 drops layer4)")
    p.add_argument("--goal-fusion", default="separate", choices=["separate", "early"],
                   help="separate: one ResNet for the frame, one for the goal (the paper's; default); early: one "
                        "ResNet over their 6-channel stack with twice the keypoints (half the encoder cost)")
    p.add_argument("--final-interval-tail", action="store_true",
                   help="the last subgoal's chunks run on past its keyframe to the episode's end (the experts' "
                        "retreat), still conditioned on it: the Can demos reach the env's success only there")
    p.add_argument("--aux-state-weight", type=float, default=0.0,
                   help="weight of the auxiliary state loss: a linear head on the image features regresses the "
                        "object's position now and the goal keyframe's end-effector and object positions and "
                        "finger opening (sim labels, training only); default 0 = the diffusion loss alone")
    p.add_argument("--state-normalisation", default="mean_std", choices=["mean_std", "positive"],
                   help="proprioception normalisation: mean_std (lerobot's) or positive (training min -> 0, "
                        "max -> 2, so the U-Net's Mish-first FiLM conditioning sees no negative inputs)")
    p.add_argument("--interval-padding", default="copy", choices=INTERVAL_PADDINGS,
                   help="action labels past an interval's end: copy (its last action repeated, lerobot's copy "
                        "padding) or hold (zero motion, the gripper's last command)")
    p.add_argument("--wrist-camera", action="store_true",
                   help="also observe robosuite's eye-in-hand camera (Diffusion Policy's robomimic setting): its "
                        "frames are rendered from the episodes' simulator states at --image-size")
    p.add_argument("--stride", type=int, default=1, help="chunk window stride for --variant real (default 1)")
    p.add_argument("--variant", default="real", choices=["real", "gen", "mix"],
                   help="goal variant to train on (gen/mix: the materialised mixed_dataset; default real)")
    p.add_argument("--ema-power", type=float, default=0.0,
                   help="EMA of the weights, decay 1 - (1 + step)^-power (Diffusion Policy: 0.75); default 0 = none, "
                        "the profiles' default")
    p.add_argument("--raw-weights", default=None, metavar="CHECKPOINT_DIR",
                   help="with --predictor: evaluate it with the raw (not EMA-averaged) weights of this training "
                        "checkpoint directory instead (saved to <out>/predictor): the EMA ablation without "
                        "retraining; a materialised predictor names it in its checkpoint_dir metadata")
    p.add_argument("--n-obs-steps", type=int, default=1, help="observation frames per chunk (default 1)")
    p.add_argument("--n-action-steps", type=int, default=None,
                   help="execute this many actions of each predicted chunk before asking again (default 8); with "
                        "--predictor: on a copy of the saved predictor, saved to <out>/predictor")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training (default 2)")
    p.add_argument("--sampler", default="ddim", choices=["ddim", "ddpm"], help="inference sampler (default ddim)")
    p.add_argument("--sampler-steps", type=int, default=10, help="DDIM steps (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the policy's initialisation, batches and "
                   "diffusion noise (the profile's predictor_training.seed; default 0): rerun with others to see how "
                   "much of a difference between two configurations is training noise")
    p.add_argument("--snapshot-steps", default="", metavar="N,N,...",
                   help="also save the policy at these training steps and run the same trials with each (a success "
                        "curve from one training run), e.g. 1000,2000")
    p.add_argument("--targets", default="both", choices=["both", "generated", "real"],
                   help="closed-loop target keyframes: planner edits, the expert's real keyframes, or both (default "
                        "both; real needs no planner in the store)")
    p.add_argument("--trials", type=int, default=20, help="closed-loop seeds (default 20; 0 skips)")
    p.add_argument("--eval-seed-base", type=int, default=None, help="first closed-loop reset seed (default: the "
                   "profile's eval_seed_base, 910000; use a block nothing was tuned on for a figure you report)")
    p.add_argument("--workers", type=int, default=2, help="trial processes (default 2)")
    p.add_argument("--lora", default=None, help="planner LoRA directory of the generated targets (default: the "
                   "materialised planner_lora)")
    p.add_argument("--retrieval-strength", type=float, default=None, help="planner retrieval strength (default: "
                   "the one stored with the LoRA; 0 = plans sampled from pure noise)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    if args.raw_weights or (args.n_action_steps and args.predictor):
        if not (args.predictor and args.out):
            p.error("--raw-weights needs --predictor (the saved policy) and --out (where the changed copy goes); "
                    "--n-action-steps with --predictor needs --out")
        saved = GoalPolicy.from_pretrained(Path(args.predictor))
        settings = saved.settings
        if args.raw_weights:
            load_raw_weights(saved.policy, Path(args.raw_weights))
        if args.n_action_steps:
            try:  # PredictorSettings checks the range (1 .. horizon - n_obs_steps + 1)
                settings = replace(settings, n_action_steps=args.n_action_steps)
            except ValueError as err:
                p.error(f"--n-action-steps: {err}")
            saved.policy.config.n_action_steps = args.n_action_steps
        model_dir = Path(args.out) / "predictor"
        save_predictor(model_dir, saved.policy, saved.pre, saved.post, settings,
                       extra={"derived_from": args.predictor, "raw_weights_checkpoint": args.raw_weights})
    elif args.predictor:
        model_dir = Path(args.predictor)
    else:
        if not args.out:
            p.error("--out is required unless --predictor is given")
        model_dir = Path(args.out) / "predictor"
    report = {"args": vars(args)}
    if not args.predictor and not args.evaluate_only:
        settings = PredictorSettings(image_size=args.image_size, crop_ratio=args.crop_ratio,
                                     goal_resolution=args.goal_resolution, backbone_stages=args.backbone_stages,
                                     n_obs_steps=args.n_obs_steps, wrist_camera=args.wrist_camera,
                                     goal_fusion=args.goal_fusion, prediction_type=args.prediction_type,
                                     final_interval_tail=args.final_interval_tail,
                                     aux_state_weight=args.aux_state_weight,
                                     state_normalisation=args.state_normalisation,
                                     interval_padding=args.interval_padding,
                                     **({"n_action_steps": args.n_action_steps} if args.n_action_steps else {}))
        if args.variant == "real":
            episodes, annotations = _episodes(args.task, args.home, "train")
            if args.wrist_camera:
                episodes = render_wrist_views(args.task, episodes, args.image_size)
            dataset = GoalChunkDataset(episodes, annotations, settings, stride=args.stride)
        else:
            from resources import ArtifactStore
            from resources.artifacts import load_training_set

            store = ArtifactStore(root=args.home) if args.home else ArtifactStore()
            episodes, annotations, edited, stride = load_training_set(store, args.task)
            if args.wrist_camera:
                episodes = render_wrist_views(args.task, episodes, args.image_size)
            dataset = GoalChunkDataset(episodes, annotations, settings, stride=stride, edited_goals=edited)
        torch.manual_seed(args.seed)
        policy, pre, post = build_policy(settings, dataset.stats())
        cfg = PredictorTrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                                   ema_power=args.ema_power)
        snapshot_steps = [int(n) for n in args.snapshot_steps.split(",") if n]
        summary = train_predictor(policy, pre, dataset, args.variant, cfg, Path(args.out) / "checkpoints", log=print,
                                  snapshot_steps=snapshot_steps,
                                  on_snapshot=lambda n: save_predictor(Path(args.out) / f"step-{n:06d}", policy, pre,
                                                                       post, settings))
        save_predictor(model_dir, policy, pre, post, settings)
        if summary["aux_state_losses"]:
            report["final_aux_state_loss"] = float(np.mean(summary["aux_state_losses"][-50:]))
        report.update(train_seconds=summary["seconds"], final_loss=float(np.mean(summary["losses"][-50:])),
                      chunks=len(dataset))
    policy = GoalPolicy.from_pretrained(model_dir)
    policy.set_sampler(args.sampler, args.sampler_steps)
    for split in ("train", "heldout"):
        eps, anns = _episodes(args.task, args.home, split)
        eps, anns = eps[:3], anns[:3]
        if policy.settings.wrist_camera:
            eps = render_wrist_views(args.task, eps, policy.image_size)
        report[f"offline_{split}"] = offline_mae(policy, eps, anns)
    if args.trials:
        from resources import load_profile

        seed_base = args.eval_seed_base if args.eval_seed_base is not None else load_profile().eval_seed_base
        report["eval_seeds"] = [seed_base, seed_base + args.trials - 1]
        generated = args.targets != "real"
        t0 = time.perf_counter()
        # the final policy is labelled "real" (whatever it trained on), its snapshots by their step
        policies = {"real": str(model_dir)}
        if args.out:
            policies.update({d.name: str(d) for d in sorted(Path(args.out).glob("step-*")) if d.is_dir()})
        results = evaluate(args.task, 128, policies, [seed_base + i for i in range(args.trials)],
                           lambda s: [spec for v in policies for spec in
                                      ([TrialSpec(v, "generated")] if generated else [])
                                      + ([TrialSpec(v, "real")] if args.targets != "generated" else [])
                                      + ([TrialSpec(v, "generated", "feedback")] if args.feedback else [])],
                           planner_dirs=(str(artifact_dir("planner_base", None, args.home)),
                                         args.lora or str(artifact_dir("planner_lora", None, args.home)))
                           if generated or args.feedback else None,
                           workers=args.workers, sampler=(args.sampler, args.sampler_steps),
                           retrieval_strength=args.retrieval_strength)
        report["closed_loop"] = success_table(results)
        report["closed_loop_seconds"] = time.perf_counter() - t0
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
