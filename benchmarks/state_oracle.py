"""Benchmark: the predictor's U-Net on the true low-dimensional state instead of images (a diagnostic).

lerobot's Diffusion Policy with no camera: proprioception as ``observation.state`` and the object's true
pose plus the goal keyframe's eef position, finger opening and object position as
``observation.environment_state``. Everything else is the image predictor's: the chunks (interval-end
padding, copy or hold as ``PredictorSettings.interval_padding``; the last subgoal's tail on Can), the
U-Net sizes, the clean-chunk target at lr 1e-3, DDIM 10, the scripted step budgets and the env's own
success check. So it measures what the data, the protocol and
the U-Net can reach when perception is perfect: if this fails, no image encoder will fix it.

    python -m benchmarks.state_oracle --task can --demos 100 --steps 3000 --trials 20 \\
        --eval-seed-base 1050000 --state-normalisation positive [--relative] [--json out.json]

Demonstrations are the scripted expert's, simulated here without a camera (seeds 1000.., as the stores');
each trial's goal comes from the expert run from that trial's initial state, as the closed loop's real
targets do. Nothing is read from or written to an artifact store.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sweet_pipeline.data.schema import Episode, EpisodeFormatError
from sweet_pipeline.evaluation.closed_loop import proprioception
from sweet_pipeline.evaluation.stats import LIFTED_M
from sweet_pipeline.keyframes.annotate import annotate_from_phases
from sweet_pipeline.predictor.configuration_goal_diffusion import INTERVAL_PADDINGS
from sweet_pipeline.predictor.dataset import interval_chunks, padded_chunk_actions
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.sim.rollout import observation_arrays, run_expert, warm_up
from sweet_pipeline.tasks import get_task_spec

STATE_DIM = 9
HORIZON = 16


def goal_vector(episode: Episode, k: int) -> np.ndarray:
    """What a goal keyframe shows, as numbers: eef position, finger qpos, object position at frame k."""
    return np.concatenate([episode.eef_pos[k], episode.gripper_qpos[k], episode.object_pos[k]])


def observation_vector(state: np.ndarray, object_pos: np.ndarray, object_quat: np.ndarray, goal: np.ndarray,
                       relative: bool) -> np.ndarray:
    """state (9) + environment state (15); ``relative``: positions as offsets from the eef."""
    if relative:
        eef = state[:3]
        return np.concatenate([state, object_pos - eef, object_quat, goal[:3] - eef, goal[3:5], goal[5:] - eef])
    return np.concatenate([state, object_pos, object_quat, goal])


def _mm(position: np.ndarray) -> list[float]:
    """A position for the trial record, in metres to the millimetre."""
    return [round(float(c), 3) for c in position]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="can", help="lift, can or square (default can)")
    p.add_argument("--demos", type=int, default=100, help="successful expert demonstrations (default 100)")
    p.add_argument("--steps", type=int, default=3000, help="training steps (default 3000)")
    p.add_argument("--batch-size", type=int, default=16, help="batch size (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initialisation, batches and noise (default 0)")
    p.add_argument("--n-action-steps", type=int, default=4, help="actions executed per chunk (default 4)")
    p.add_argument("--trials", type=int, default=20, help="closed-loop trials (default 20)")
    p.add_argument("--eval-seed-base", type=int, default=1050000, help="first trial seed (default 1050000)")
    p.add_argument("--final-tail", choices=["auto", "on", "off"], default="auto",
                   help="the last subgoal's chunks run on to the episode end (auto: on for Can, as cpu-table2)")
    p.add_argument("--state-normalisation", choices=["mean_std", "positive"], default="mean_std",
                   help="inputs by mean/std (lerobot's) or min -> 0, max -> 2 (PredictorSettings."
                        "state_normalisation); the U-Net's FiLM conditioning starts with a Mish")
    p.add_argument("--relative", action="store_true", help="object and goal positions as offsets from the eef")
    p.add_argument("--expert-noise", type=float, default=0.08, help="expert action noise (default 0.08, the stores')")
    p.add_argument("--clean-labels", action="store_true",
                   help="DART-style demos: execute the noisy action, record the expert's noise-free one")
    p.add_argument("--budget-scale", type=float, default=1.0,
                   help="multiply each subgoal's scripted step budget (default 1: the closed loop's); a diagnostic "
                        "of whether the policy runs out of time")
    p.add_argument("--padding", choices=INTERVAL_PADDINGS, default="copy",
                   help="labels past an interval's end: copy its last action (lerobot's copy padding, the "
                        "predictor's; default) or hold: zero arm motion, the last gripper command")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", type=Path, default=None, help="also write the summary and every trial here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    spec = get_task_spec(args.task)
    tail = args.task == "can" if args.final_tail == "auto" else args.final_tail == "on"
    sim = make_env(spec, 64)
    t0 = time.perf_counter()
    demos, seed = [], 1000
    with tqdm(total=args.demos, desc=f"{args.task} demos") as bar:
        while len(demos) < args.demos:
            episode, ok = run_expert(sim, seed, noise_std=args.expert_noise, clean_labels=args.clean_labels)
            seed += 1
            if ok:
                demos.append((episode, annotate_from_phases(spec, episode, len(demos), sim.camera_matrix(),
                                                            sim.image_size)))
                bar.update()
    demo_seconds = time.perf_counter() - t0
    rows, labels, pads = [], [], []
    # the image predictor's own windows and padding (copy or hold), the last subgoal's tail where set
    for chunk in interval_chunks([annotation for _, annotation in demos], 1, tail):
        episode = demos[chunk.episode][0]
        label, pad = padded_chunk_actions(episode.actions, chunk.start, HORIZON, chunk.action_end, args.padding)
        pads.append(pad)
        labels.append(label)
        rows.append(observation_vector(episode.state[chunk.start], episode.object_pos[chunk.start],
                                       episode.object_quat[chunk.start], goal_vector(episode, chunk.interval_end),
                                       args.relative))
    x = torch.tensor(np.array(rows), dtype=torch.float32)
    a = torch.tensor(np.array(labels), dtype=torch.float32)
    pad = torch.tensor(np.array(pads))
    if args.state_normalisation == "positive":
        lo, hi = x.min(0).values, x.max(0).values
        centre, scale = lo, ((hi - lo) / 2).clamp_min(1e-3)
    else:
        centre, scale = x.mean(0), x.std(0).clamp_min(1e-3)
    a_min, a_range = a.reshape(-1, 7).min(0).values, (a.reshape(-1, 7).max(0).values - a.reshape(-1, 7).min(0).values)
    a_range = a_range.clamp_min(1e-6)
    xn, an = (x - centre) / scale, (a - a_min) / a_range * 2 - 1

    from diffusers import DDIMScheduler
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    env_dim = x.shape[1] - STATE_DIM
    config = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
                        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_dim,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
        n_obs_steps=1, horizon=HORIZON, n_action_steps=args.n_action_steps, drop_n_last_frames=0,
        down_dims=(64, 128, 256), diffusion_step_embed_dim=64, num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2", prediction_type="sample", device="cpu", push_to_hub=False)
    torch.manual_seed(args.seed)
    policy = DiffusionPolicy(config)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, betas=(0.95, 0.999), weight_decay=1e-6)
    warm = max(1, min(200, args.steps // 10))
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: (k + 1) / warm if k < warm else
                                                 0.5 * (1 + np.cos(np.pi * (k - warm) / max(1, args.steps - warm))))
    batches = torch.Generator().manual_seed(args.seed)
    t0 = time.perf_counter()
    policy.train()
    losses = []
    for _ in tqdm(range(args.steps), desc="training"):
        ix = torch.randint(len(xn), (args.batch_size,), generator=batches)
        loss, _ = policy.forward({"observation.state": xn[ix, None, :STATE_DIM],
                                  "observation.environment_state": xn[ix, None, STATE_DIM:],
                                  "action": an[ix], "action_is_pad": pad[ix]})
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        opt.step()
        schedule.step()
        losses.append(float(loss.detach()))
    train_seconds = time.perf_counter() - t0
    policy.eval()
    policy.diffusion.noise_scheduler = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                                                     clip_sample=True, clip_sample_range=1.0, prediction_type="sample")
    policy.diffusion.num_inference_steps = 10

    budgets = [round(b * args.budget_scale) for b in spec.step_budgets(scripted=True)]
    object_key = spec.object_obs[0]
    trials = []
    t0 = time.perf_counter()
    for trial_seed in tqdm(range(args.eval_seed_base, args.eval_seed_base + args.trials), desc="trials"):
        reference, ok = run_expert(sim, trial_seed)  # the store's noise: the goals a real target would show
        if not ok:
            trials.append({"seed": trial_seed, "excluded": "the expert failed from this state"})
            continue
        try:
            annotation = annotate_from_phases(spec, reference, 0, sim.camera_matrix(), sim.image_size)
        except EpisodeFormatError as err:  # the closed loop excludes such a seed too (_prepare_seed)
            trials.append({"seed": trial_seed, "excluded": f"no reference: {err}"})
            continue
        goals = [goal_vector(reference, tr.end_frame) for tr in annotation.transitions]
        obs = warm_up(sim, trial_seed)
        noise = torch.Generator().manual_seed(trial_seed)
        z0, lift, success, object_at_end = float(obs[object_key][2]), 0.0, False, []
        for m, budget in enumerate(budgets):
            t = 0
            while t < budget and not success:
                o = observation_arrays(sim, obs)
                v = observation_vector(proprioception(obs, sim), o["object_pos"], o["object_quat"], goals[m],
                                       args.relative)
                vn = (torch.tensor(v, dtype=torch.float32) - centre) / scale
                with torch.no_grad():
                    chunk = policy.diffusion.generate_actions(
                        {"observation.state": vn[None, None, :STATE_DIM],
                         "observation.environment_state": vn[None, None, STATE_DIM:]},
                        noise=torch.randn((1, HORIZON, 7), generator=noise))
                chunk = ((chunk[0] + 1) / 2 * a_range + a_min).numpy()
                for action in chunk[: min(args.n_action_steps, budget - t)]:
                    obs = sim.step(action)
                    t += 1
                    lift = max(lift, float(obs[object_key][2]) - z0)
                    if m == len(budgets) - 1 and sim.success():
                        success = True
                        break
            # every subgoal but the last runs its whole budget: where the object is when the next goal is shown
            object_at_end.append(_mm(obs[object_key][:3]))
        trials.append({"seed": trial_seed, "success": success, "object_lift_m": lift,
                       "object_at_subgoal_end": object_at_end,
                       "goal_object": [_mm(reference.object_pos[tr.end_frame]) for tr in annotation.transitions]})
    sim.close()
    run = [r for r in trials if "success" in r]
    summary = {"task": args.task, "demos": args.demos, "chunks": len(xn), "steps": args.steps,
               "batch_size": args.batch_size, "seed": args.seed, "n_action_steps": args.n_action_steps,
               "final_tail": tail, "state_normalisation": args.state_normalisation, "relative": args.relative,
               "expert_noise": args.expert_noise, "clean_labels": args.clean_labels, "budgets": budgets,
               "padding": args.padding,
               "success": sum(r["success"] for r in run), "trials": len(run),
               "failed_never_lifted": sum(not r["success"] and r["object_lift_m"] < LIFTED_M for r in run),
               "final_loss": float(np.mean(losses[-100:])) if losses else None,
               "seconds": {"demos": round(demo_seconds), "training": round(train_seconds),
                           "trials": round(time.perf_counter() - t0)}}
    print(json.dumps(summary))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "trials": trials}, indent=1))


if __name__ == "__main__":
    main()
