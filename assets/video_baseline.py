"""Stage 5: the dense video-rollout baseline (the paper's Wan2.2 TI2V comparison): wan-tiny trained
on dense clips of the planner's training episodes, in the planner's wall-clock budget; then, per
task, its keyframes on the held-out transitions, scored with the planner's metrics, and seconds per
plan of both methods measured in one run."""

import json
import time

import numpy as np
import torch
from dagster import AssetExecutionContext, DataVersion, Failure, MaterializeResult, MetadataValue, asset

from assets.annotations import ASSET as ANNOTATIONS
from assets.arrow_frames import ASSET as ARROWS
from assets.episodes import ASSET as EPISODES
from assets.metadata import preview_metadata
from assets.partitions import task_partitions
from assets.planner import (
    BASE,
    FROM_NOISE,
    LORA,
    PROBE,
    _all_inputs,
    _checkpoints,
    _load_task_data,
    _train_and_store,
    from_noise,
    load_planner,
    run_key,
)
from resources import ArtifactStore, SweetConfig
from sweet_pipeline.evaluation.keyframe_eval import metric_rows, nearest_training_keyframe
from sweet_pipeline.evaluation.metrics import LpipsScorer
from sweet_pipeline.evaluation.probe import load_probe, transition_truth
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.keyframes.triplets import load_triplets
from sweet_pipeline.planner.arrow_providers import from_annotation
from sweet_pipeline.planner.base import ArrowCue, plan
from sweet_pipeline.planner.data import ClipSampler, MixedSampler
from sweet_pipeline.planner.training import TrainConfig
from sweet_pipeline.tasks import TASK_NAMES
from sweet_pipeline.video_baseline.wan_tiny import WanTiny, WanTinyConfig, WanTinyPlanner, save_wan_tiny

MODEL, ASSET = "video_baseline_model", "video_baseline"
MODEL_CODE_VERSION, CODE_VERSION = "wan-tiny-1", "video-eval-2"  # 2: + kontext-tiny from-noise rows
METRICS_FILE, LATENCY_FILE = "metrics.json", "latency.json"


def planner_training_seconds(store: ArtifactStore) -> float:
    """The editor's measured training time (base + LoRA), the video baseline's budget."""
    total = 0.0
    for name in (BASE, LORA):
        summary = json.loads((store.path(name, None) / "training.json").read_text())
        total += float(summary.get("total_seconds", summary["seconds"]))
    return total


def wan_run_key(inputs: dict[str, str], cfg: TrainConfig, clip_frames: int, budget: float) -> str:
    """The wan-tiny run's checkpoint key. The planner's artifacts enter only through the budget (their
    training seconds): wan-tiny never reads their weights, so a LoRA re-materialised with the same
    training time (e.g. a new exemplar bank) resumes the finished run instead of retraining it."""
    data = {k: v for k, v in inputs.items() if k not in (BASE, LORA)}
    return run_key(data, cfg.seed, cfg.steps, cfg.batch_size, cfg.lr, clip_frames, round(budget))


def _require_cpu_backend(sweet_config: SweetConfig) -> None:
    if sweet_config.video_backend != "wan-tiny":
        raise Failure(f"video_backend={sweet_config.video_backend!r}: only wan-tiny is wired into the asset graph; "
                      "use sweet_pipeline.video_baseline.wan_ti2v directly on a GPU machine")


@asset(
    name=MODEL, deps=[EPISODES, ANNOTATIONS, BASE, LORA], code_version=MODEL_CODE_VERSION, group_name="video_baseline",
    kinds={"pytorch"},
    description="wan-tiny (diffusers WanTransformer3DModel, Wan2.2-TI2V conditioning: clean first frame at timestep 0) "
    "trained from scratch on dense clips between keyframes of the planner's training episodes, all tasks, with the "
    "planner's text encoder and resolution, for the planner's measured training seconds.",
)
def video_baseline_model(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    _require_cpu_backend(sweet_config)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {**_all_inputs(store, [EPISODES, ANNOTATIONS]), BASE: store.data_version(BASE, None),
              LORA: store.data_version(LORA, None)}
    budget = sweet_config.video_budget_seconds or planner_training_seconds(store)
    samplers = []
    for task in TASK_NAMES:
        episodes, annotations, meta = _load_task_data(store, task)
        samplers.append(ClipSampler(episodes, annotations, np.asarray(meta["camera_matrix"]),
                                    sweet_config.video_clip_frames, arrow_dropout=sweet_config.arrow_dropout))
    size = sweet_config.planner_image_size
    model = WanTiny(WanTinyConfig(image_size=size, patch_size=16 if size >= 128 else 8,
                                  clip_frames=sweet_config.video_clip_frames,
                                  num_inference_steps=sweet_config.planner_inference_steps))
    cfg = TrainConfig(steps=sweet_config.video_max_steps, batch_size=sweet_config.video_batch_size,
                      lr=sweet_config.planner_lr, seed=sweet_config.planner_seed, max_seconds=budget,
                      checkpoint_every=max(1, min(25, sweet_config.video_max_steps)))
    context.log.info(f"wan-tiny: training for {budget:.0f} s (the planner's base + LoRA training time), "
                     f"clips of {cfg.batch_size} x {sweet_config.video_clip_frames} frames")
    ckpt = _checkpoints(store, MODEL) / wan_run_key(inputs, cfg, sweet_config.video_clip_frames, budget)
    result = _train_and_store(context, store, MODEL, MODEL_CODE_VERSION, model, MixedSampler(samplers), cfg, ckpt,
                              inputs, save_wan_tiny)
    result.metadata["budget_seconds"] = MetadataValue.float(round(budget, 1))
    return result


def _time_plans(planner, firsts: list[np.ndarray], steps: list, seed: int) -> tuple[list[list[np.ndarray]], float]:
    """Plans one at a time (a user's call), seconds per plan averaged."""
    plans, t0 = [], time.perf_counter()
    for o0, st in zip(firsts, steps):
        plans.append(plan(planner, o0, st, seed=seed))
    return plans, (time.perf_counter() - t0) / max(len(firsts), 1)


@asset(
    name=ASSET, partitions_def=task_partitions, deps=[MODEL, LORA, BASE, ARROWS, EPISODES, PROBE],
    code_version=CODE_VERSION, group_name="video_baseline", kinds={"pytorch"},
    description="Held-out transitions of one task: wan-tiny keyframes (last frame of the generated clip) with and "
    "without the cue, scored with the planner's metrics beside kontext-tiny and identity; seconds per full plan "
    "for both methods, measured in the same run on the same machine.",
)
def video_baseline(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    from safetensors.numpy import save_file

    task = context.partition_key
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {MODEL: store.data_version(MODEL, None), LORA: store.data_version(LORA, None),
              **store.input_versions([ARROWS, EPISODES, PROBE], task)}
    video = WanTinyPlanner.from_pretrained(store.path(MODEL, None), num_steps=sweet_config.planner_inference_steps)
    editor = load_planner(store, sweet_config)
    arrays, infos = load_triplets(store.path(ARROWS, task))
    held = [k for k, i in enumerate(infos) if i.split == "heldout"]
    if not held:
        raise Failure(f"{task}: {store.path(ARROWS, task)} has no held-out transitions (heldout_per_task = 0)")
    episodes, annotations, meta = _load_task_data(store, task)
    size, seed = meta["image_size"], sweet_config.planner_seed
    sources, targets = arrays["source_frames"][held], arrays["target_frames"][held]
    prompts = [infos[k].prompt for k in held]
    cues = [ArrowCue.of_transition(infos[k]) for k in held]
    t0 = time.perf_counter()
    clips = video.rollout_batch(sources, prompts, cues, seed=seed)
    video_language_only = video.edit_batch(sources, prompts, [None] * len(held), seed=seed)
    context.log.info(f"{task}: {2 * len(held)} wan-tiny rollouts in {time.perf_counter() - t0:.1f} s")
    train = [k for k, i in enumerate(infos) if i.split == "train"]
    nearest = nearest_training_keyframe(sources, [infos[k].step for k in held], arrays["source_frames"][train],
                                        arrays["target_frames"][train], [infos[k].step for k in train])
    # the editor's rows are recomputed here so Table 1 comes from one run on one machine
    predictions = {"wan-tiny+arrow": clips[:, -1], "wan-tiny (language only)": video_language_only,
                   "kontext-tiny+arrow": editor.edit_batch(sources, prompts, cues, seed=seed),
                   "kontext-tiny (language only)": editor.edit_batch(sources, prompts, [None] * len(held), seed=seed),
                   "identity": sources, "nearest training keyframe": nearest}
    if editor.retrieval_strength:  # wan-tiny samples from noise: this row is the like-for-like editor
        predictions[FROM_NOISE] = from_noise(editor).edit_batch(sources, prompts, cues, seed=seed)
    probe = load_probe(store.path(PROBE, task))
    truth = transition_truth(episodes, [infos[k] for k in held], np.asarray(meta["camera_matrix"]), size)
    rows = metric_rows(predictions, targets, truth["end_points"], truth["end_closed"], probe, size,
                       LpipsScorer(sweet_config.lpips_weights), task=task, split="heldout")

    # seconds per full successive plan, both methods, same held-out first frames, same machine, one run
    by_index = {e.meta["episode_index"]: e for e in episodes}
    held_anns = [a for a in annotations if by_index[a.episode_index].meta["split"] == "heldout"]
    held_anns = held_anns[: sweet_config.video_latency_plans]
    firsts = [by_index[a.episode_index].images[0] for a in held_anns]
    steps = [from_annotation(a) for a in held_anns]
    video_plans, video_s = _time_plans(video, firsts, steps, seed)
    editor_plans, editor_s = _time_plans(editor, firsts, steps, seed)
    latency = [{"method": "wan-tiny", "seconds_per_plan": video_s, "frames_generated_per_plan":
                len(steps[0]) * (sweet_config.video_clip_frames - 1)},
               {"method": "kontext-tiny", "seconds_per_plan": editor_s, "frames_generated_per_plan": len(steps[0]),
                "retrieval_strength": editor.retrieval_strength}]
    if editor.retrieval_strength:  # retrieval init runs a fraction of the Euler steps: time the full ones too
        latency.append({"method": "kontext-tiny (from noise)", "frames_generated_per_plan": len(steps[0]),
                        "seconds_per_plan": _time_plans(from_noise(editor), firsts, steps, seed)[1]})
    for row in latency:
        row.update(task=task, device="cpu", torch_threads=sweet_config.torch_threads, image_size=size,
                   keyframes_per_plan=len(steps[0]), plans_timed=len(firsts))
    context.log.info(f"{task}: seconds per {len(steps[0])}-keyframe plan: wan-tiny {video_s:.2f}, "
                     f"kontext-tiny {editor_s:.2f} ({video_s / editor_s:.1f}x)")

    with store.write(ASSET, task, inputs=inputs, code_version=CODE_VERSION) as tmp:
        save_file({"clips_with_arrow": np.ascontiguousarray(clips),
                   "keyframes_language_only": np.ascontiguousarray(video_language_only),
                   "plans": np.ascontiguousarray(np.stack([np.stack(p) for p in video_plans])),
                   "editor_plans": np.ascontiguousarray(np.stack([np.stack(p) for p in editor_plans]))},
                  str(tmp / "video.safetensors"))
        (tmp / METRICS_FILE).write_text(json.dumps(rows, indent=1))
        (tmp / LATENCY_FILE).write_text(json.dumps(latency, indent=1))
        (tmp / "index.json").write_text(json.dumps({"heldout_triplets": held, "seed": seed, "prompts": prompts,
                                                    "plan_episodes": [a.episode_index for a in held_anns]}, indent=1))
        strip = np.concatenate([
            keyframe_strip([arrays["arrow_frames"][held[0]], *clips[0]], ["arrow frame"] +
                           [f"wan f{j + 1}" for j in range(clips.shape[1])]),
            keyframe_strip([sources[0], *[np.zeros_like(sources[0])] * (clips.shape[1] - 2),
                            predictions["kontext-tiny+arrow"][0], targets[0]],
                           ["source"] + [""] * (clips.shape[1] - 2) + ["kontext-tiny", "ground truth"])], 0)
        preview = preview_metadata(strip, tmp / "preview.png")
    table = "| method | MSE | PSNR | SSIM | task-state px |\n|---|---|---|---|---|\n" + "".join(
        f"| {r['method']} | {r['mse']:.4f} | {r['psnr']:.2f} | {r['ssim']:.3f} | {r['task_state_error']:.2f} |\n"
        for r in rows)
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, task)),
        metadata={"heldout_transitions": len(held), "heldout_metrics": MetadataValue.md(table),
                  "wan_tiny_seconds_per_plan": MetadataValue.float(round(video_s, 3)),
                  "kontext_tiny_seconds_per_plan": MetadataValue.float(round(editor_s, 3)),
                  "latency_ratio": MetadataValue.float(round(video_s / editor_s, 2)),
                  "inputs": MetadataValue.json(inputs), **preview},
    )
