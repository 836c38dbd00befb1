"""Stage 5: the dense video-rollout baseline (the paper's Wan2.2 TI2V comparison): the video backend trained
on dense clips of the planner's training episodes, in the planner's wall-clock budget; then, per
task, its keyframes on the held-out transitions, scored with the planner's metrics, and seconds per
plan of both methods measured in one run."""

import json
import time

import numpy as np
import torch
from dagster import AssetExecutionContext, DataVersion, Failure, MaterializeResult, MetadataValue, asset

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    ANNOTATIONS,
    ARROWS,
    BASE,
    EPISODES,
    LATENCY_FILE,
    LORA,
    METRICS_FILE,
    PROBE,
    VIDEO,
    VIDEO_FILE,
    VIDEO_INDEX_FILE,
    VIDEO_MODEL,
    all_task_inputs,
    backend_run_settings,
    checkpoints_dir,
    load_task_data,
    load_task_triplets,
    load_training_summary,
    planner_dirs,
    run_key,
)
from resources.metadata import metric_cell, preview_metadata, training_result, version_of
from resources.partitions import task_partitions
from resources.pools import INFERENCE_POOL, TRAINING_POOL
from sweet_pipeline.backends import load_planner, load_video_planner, make_backend
from sweet_pipeline.data.lerobot_io import camera_matrix_of
from sweet_pipeline.evaluation.keyframe_eval import HeldOutSet
from sweet_pipeline.evaluation.metrics import LpipsScorer
from sweet_pipeline.evaluation.probe import load_probe
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.planner.arrow_providers import from_annotation
from sweet_pipeline.planner.base import plan
from sweet_pipeline.planner.data import ClipSampler, MixedSampler
from sweet_pipeline.planner.training import TrainConfig
from sweet_pipeline.tasks import TASK_NAMES

MODEL_CODE_VERSION, CODE_VERSION = "video-model-2", "video-eval-4"  # eval 4: unseen-scene rows


def planner_training_seconds(store: ArtifactStore) -> float:
    """The editor's measured training time (base + LoRA), the video baseline's budget."""
    total = 0.0
    for name in (BASE, LORA):
        summary = load_training_summary(store, name)
        total += float(summary.get("total_seconds", summary["seconds"]))
    return total


def wan_run_key(inputs: dict[str, str], cfg: TrainConfig, clip_frames: int, budget: float, *backend) -> str:
    """The video model's checkpoint key. The planner's artifacts enter only through the budget (their
    training seconds): the video model never reads their weights, so a LoRA re-materialised with the same
    training time (e.g. a new exemplar bank) resumes the finished run instead of retraining it."""
    data = {k: v for k, v in inputs.items() if k not in (BASE, LORA)}
    return run_key(data, cfg.seed, cfg.steps, cfg.batch_size, cfg.lr, clip_frames, round(budget), *backend)


@asset(
    name=VIDEO_MODEL, pool=TRAINING_POOL,
    deps=[EPISODES, ANNOTATIONS, BASE, LORA], code_version=MODEL_CODE_VERSION,
    group_name="video_baseline", kinds={"pytorch"},
    description="The dense video baseline, trained on dense clips between keyframes of the planner's training "
    "episodes, all tasks, for the planner's measured training seconds. wan-tiny: diffusers WanTransformer3DModel "
    "with Wan2.2-TI2V conditioning (clean first frame at timestep 0) from scratch, with the planner's text encoder "
    "and resolution. wan2.2-ti2v: a LoRA on Wan2.2 TI2V 5B from the configured local directory.",
)
def video_baseline_model(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    sweet_config = sweet_config.reads(VIDEO_MODEL)
    torch.set_num_threads(sweet_config.torch_threads)
    backend = make_backend("video", sweet_config.video_backend, sweet_config.video_backend_settings())
    backend.check_weights()
    inputs = {**all_task_inputs(store, [EPISODES, ANNOTATIONS]), BASE: store.data_version(BASE, None),
              LORA: store.data_version(LORA, None)}
    budget = sweet_config.video_budget_seconds or planner_training_seconds(store)
    samplers = []
    for task in TASK_NAMES:
        episodes, annotations, meta = load_task_data(store, task)
        samplers.append(ClipSampler(episodes, annotations, camera_matrix_of(meta),
                                    sweet_config.video_clip_frames, arrow_dropout=sweet_config.arrow_dropout))
    cfg = TrainConfig(steps=sweet_config.video_max_steps, batch_size=sweet_config.video_batch_size,
                      lr=sweet_config.planner_lr, seed=sweet_config.planner_seed, max_seconds=budget,
                      checkpoint_every=max(1, min(25, sweet_config.video_max_steps)))
    context.log.info(f"{backend.name}: training for {budget:.0f} s (the planner's base + LoRA training time), "
                     f"clips of {cfg.batch_size} x {sweet_config.video_clip_frames} frames")
    extra = backend_run_settings(sweet_config.video_backend, "wan-tiny", sweet_config.video_options,
                                 sweet_config.planner_image_size, sweet_config.device)
    ckpt = checkpoints_dir(store, VIDEO_MODEL) / wan_run_key(inputs, cfg, sweet_config.video_clip_frames, budget,
                                                              *extra)
    summary = backend.train(MixedSampler(samplers).sample, cfg, ckpt, log=context.log.info)
    return training_result(context, store, VIDEO_MODEL, None, inputs, summary, backend.save,
                           backend.parameter_counts(),
                           extra_metadata={"backend": backend.name, "budget_seconds": MetadataValue.float(
                               round(budget, 1))})


def _table1_predictions(video, editor, split_set: HeldOutSet, seed: int) -> tuple:
    """One split's Table 1 predictions: the video baseline's rollouts (with the cue) and language-only
    keyframes, the editor's rows recomputed here (one run on one machine) and the baselines.
    Returns (clips, video language-only keyframes, predictions by method)."""
    clips = video.rollout_batch(split_set.sources, split_set.prompts, split_set.cues, seed=seed)
    language_only = video.edit_batch(split_set.sources, split_set.prompts, [None] * len(split_set), seed=seed)
    predictions = {f"{video.name}+arrow": clips[:, -1], f"{video.name} (language only)": language_only,
                   **split_set.planner_predictions(editor, seed), **split_set.baselines()}
    return clips, language_only, predictions


def _time_plans(planner, firsts: list[np.ndarray], steps: list, seed: int) -> tuple[list[list[np.ndarray]], float]:
    """Plans one at a time (a user's call), seconds per plan averaged."""
    plans, t0 = [], time.perf_counter()
    for o0, st in zip(firsts, steps):
        plans.append(plan(planner, o0, st, seed=seed))
    return plans, (time.perf_counter() - t0) / max(len(firsts), 1)


@asset(
    name=VIDEO, pool=INFERENCE_POOL,
    partitions_def=task_partitions, deps=[VIDEO_MODEL, LORA, BASE, ARROWS, EPISODES, PROBE],
    code_version=CODE_VERSION, group_name="video_baseline", kinds={"pytorch"},
    description="Held-out transitions of one task: the video baseline's keyframes (last frame of the generated "
    "clip) with and without the cue, scored with the planner's metrics beside the planner, identity and the nearest "
    "training keyframe; seconds per full plan for both methods, measured in the same run on the same machine.",
)
def video_baseline(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    from safetensors.numpy import save_file

    task = context.partition_key
    sweet_config = sweet_config.reads(VIDEO)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {VIDEO_MODEL: store.data_version(VIDEO_MODEL, None), LORA: store.data_version(LORA, None),
              **store.input_versions([ARROWS, EPISODES, PROBE], task)}
    video = load_video_planner(store.path(VIDEO_MODEL, None), device=sweet_config.device)
    editor = load_planner(*planner_dirs(store), device=sweet_config.device)
    arrays, infos = load_task_triplets(store, task)
    episodes, annotations, meta = load_task_data(store, task)
    size, seed = meta["image_size"], sweet_config.planner_seed
    held_out = HeldOutSet(arrays, infos, episodes, camera_matrix_of(meta), size)
    unseen = HeldOutSet(arrays, infos, episodes, camera_matrix_of(meta), size, split="unseen")
    if not len(held_out):
        raise Failure(f"{task}: {store.path(ARROWS, task)} has no held-out transitions (heldout_per_task = 0)")
    held, sources, targets, prompts = held_out.indices, held_out.sources, held_out.targets, held_out.prompts
    probe = load_probe(store.path(PROBE, task))
    lpips = LpipsScorer(sweet_config.lpips_weights)
    t0 = time.perf_counter()
    clips, video_language_only, predictions = _table1_predictions(video, editor, held_out, seed)
    context.log.info(f"{task}: {2 * len(held)} {video.name} rollouts and the editor's rows for {len(held)} held-out "
                     f"transitions in {time.perf_counter() - t0:.1f} s")
    rows = held_out.score(predictions, probe, lpips, task=task)
    if len(unseen):  # the same methods on the unseen-scene episodes: how far each drops off its training scenes
        rows += unseen.score(_table1_predictions(video, editor, unseen, seed)[2], probe, lpips, task=task)

    # seconds per full successive plan, both methods, same held-out first frames, same machine, one run
    by_index = {e.meta["episode_index"]: e for e in episodes}
    held_anns = [a for a in annotations if by_index[a.episode_index].meta["split"] == "heldout"]
    held_anns = held_anns[: sweet_config.video_latency_plans]
    firsts = [by_index[a.episode_index].images[0] for a in held_anns]
    steps = [from_annotation(a) for a in held_anns]
    video_plans, video_s = _time_plans(video, firsts, steps, seed)
    editor_plans, editor_s = _time_plans(editor, firsts, steps, seed)
    clip_frames = clips.shape[1]
    latency = [{"method": video.name, "role": "video", "seconds_per_plan": video_s, "frames_generated_per_plan":
                len(steps[0]) * clip_frames},
               {"method": editor.name, "role": "editor", "seconds_per_plan": editor_s,
                "frames_generated_per_plan": len(steps[0]), "retrieval_strength": editor.retrieval_strength}]
    if editor.retrieval_strength:  # retrieval init runs a fraction of the Euler steps: time the full ones too
        latency.append({"method": f"{editor.name} (from noise)", "role": "editor (from noise)",
                        "frames_generated_per_plan": len(steps[0]),
                        "seconds_per_plan": _time_plans(editor.without_retrieval(), firsts, steps, seed)[1]})
    for row in latency:
        row.update(task=task, device=sweet_config.device, torch_threads=sweet_config.torch_threads, image_size=size,
                   keyframes_per_plan=len(steps[0]), plans_timed=len(firsts))
    context.log.info(f"{task}: seconds per {len(steps[0])}-keyframe plan: {video.name} {video_s:.2f}, "
                     f"{editor.name} {editor_s:.2f} ({video_s / editor_s:.1f}x)")

    with store.write(VIDEO, task, inputs=inputs, code_version=version_of(context)) as tmp:
        save_file({"clips_with_arrow": np.ascontiguousarray(clips),
                   "keyframes_language_only": np.ascontiguousarray(video_language_only),
                   "plans": np.ascontiguousarray(np.stack([np.stack(p) for p in video_plans])),
                   "editor_plans": np.ascontiguousarray(np.stack([np.stack(p) for p in editor_plans]))},
                  str(tmp / VIDEO_FILE))
        (tmp / METRICS_FILE).write_text(json.dumps(rows, indent=1))
        (tmp / LATENCY_FILE).write_text(json.dumps(latency, indent=1))
        (tmp / VIDEO_INDEX_FILE).write_text(json.dumps({"heldout_triplets": held, "seed": seed, "prompts": prompts,
                                                    "plan_episodes": [a.episode_index for a in held_anns]}, indent=1))
        strip = np.concatenate([
            keyframe_strip([held_out.arrow_frames[0], *clips[0]], ["arrow frame"] +
                           [f"video f{j + 1}" for j in range(clips.shape[1])]),
            keyframe_strip([sources[0], *[np.zeros_like(sources[0])] * (clips.shape[1] - 2),
                            predictions[f"{editor.name}+arrow"][0], targets[0]],
                           ["source"] + [""] * (clips.shape[1] - 2) + [editor.name, "ground truth"])], 0)
        preview = preview_metadata(strip, tmp / "preview.png")
    table = "| method | MSE | PSNR | SSIM | task-state px |\n|---|---|---|---|---|\n" + "".join(
        f"| {r['method']} | {r['mse']:.4f} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
        f"{metric_cell(r.get('task_state_error'))} |\n"
        for r in rows)
    return MaterializeResult(
        data_version=DataVersion(store.data_version(VIDEO, task)),
        metadata={"heldout_transitions": len(held), "heldout_metrics": MetadataValue.md(table),
                  "video_backend": video.name, "planner_backend": editor.name,
                  "video_seconds_per_plan": MetadataValue.float(round(video_s, 3)),
                  "editor_seconds_per_plan": MetadataValue.float(round(editor_s, 3)),
                  "latency_ratio": MetadataValue.float(round(video_s / editor_s, 2)),
                  "inputs": MetadataValue.json(inputs), **preview},
    )
