"""Stage 4: the image-editing planner: task-state probe, base editor, planner LoRA, edited targets."""

import json
import time

import numpy as np
import torch
from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    ANNOTATIONS,
    ARROWS,
    BASE,
    COUNTERFACTUALS,
    EDITS,
    EDITS_FILE,
    EDITS_INDEX_FILE,
    EPISODES,
    LORA,
    METRICS_FILE,
    PROBE,
    PROBE_DISPLACED_FLOOR_FILE,
    PROBE_FINGER_PAIRS_FLOOR_FILE,
    PROBE_FLOOR_FILE,
    all_task_inputs,
    backend_run_settings,
    checkpoints_dir,
    counterfactual_count,
    displaced_frames,
    exemplar_bank,
    load_dataset_meta,
    load_episodes,
    load_task_data,
    load_task_triplets,
    planner_dirs,
    run_key,
)
from resources.metadata import metric_cell, preview_metadata, training_result, version_of
from resources.partitions import task_partitions
from resources.pools import INFERENCE_POOL, SIMULATION_POOL, TRAINING_POOL
from sweet_pipeline.backends import load_planner, make_backend
from sweet_pipeline.data.lerobot_io import camera_matrix_of
from sweet_pipeline.evaluation.keyframe_eval import HeldOutSet
from sweet_pipeline.evaluation.metrics import LpipsScorer
from sweet_pipeline.evaluation.probe import (
    CLOSED_WIDTH,
    ProbeConfig,
    finger_reader_frames,
    fingers_show_command,
    load_probe,
    mark_probe_unavailable,
    probe_labels,
    save_probe,
    task_state_error,
    train_probe,
)
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.planner.arrow_providers import from_annotation
from sweet_pipeline.planner.base import ArrowCue, plan_batch
from sweet_pipeline.planner.data import FramePairSampler, MixedSampler, TransitionSampler
from sweet_pipeline.planner.training import TrainConfig
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.sim.finger_swaps import finger_swap_pairs
from sweet_pipeline.tasks import TASK_NAMES, get_task_spec

# code versions: bump when the code changes what an asset writes; configuration is versioned apart
# (resources.config.ASSET_SETTINGS, folded in by assets.definitions)
# 7: and on finger-swapped pairs of training frames; 8: open/closed from a finger reader on a full-resolution crop
PROBE_CODE_VERSION = "probe-9"  # 9: the finger reader also learns the reset frames (finger_reader_frames)
BASE_CODE_VERSION = "base-2"
LORA_CODE_VERSION = "lora-4"
EDITS_CODE_VERSION = "edits-5"  # 5: unseen-scene rows; task-state unavailable for recorded tasks


@asset(
    # the data stage's pool: with data workers the probe trains on its worker's one thread beside the other
    # worker's renderer, and waiting for a training slot left a core idle (docs/BENCHMARKS.md)
    name=PROBE, pool=SIMULATION_POOL,
    partitions_def=task_partitions, deps=[EPISODES, COUNTERFACTUALS], code_version=PROBE_CODE_VERSION,
    group_name="planner", kinds={"pytorch", "mujoco"},
    description="Small CNN reading gripper and object image positions and gripper closed/open from a frame, "
    "trained on real training-split frames, on the task's counterfactual exemplars (arms off the demonstrations' "
    "paths, exact state from the simulator) and on finger-swapped pairs (a training frame re-rendered with the "
    "fingers in the other state); scores generated keyframes on task state. Its own errors on real held-out "
    "frames, on held-back displaced frames and on finger-swapped held-out pairs are stored beside it.",
)
def task_state_probe(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(PROBE)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = store.input_versions([EPISODES, COUNTERFACTUALS], task)
    meta = load_dataset_meta(store, task)
    camera, size = camera_matrix_of(meta), meta["image_size"]
    episodes = load_episodes(store, task)
    if camera is None or not all(e.simulated for e in episodes):
        reason = (f"{task}: recorded episodes ({meta.get('source_kind', 'recorded')} source) carry no object "
                  "positions to train the probe on; task-state metrics for this task are unavailable")
        context.log.warning(reason)
        with store.write(PROBE, task, inputs=inputs, code_version=version_of(context)) as tmp:
            mark_probe_unavailable(tmp, reason)
        return MaterializeResult(data_version=DataVersion(store.data_version(PROBE, task)),
                                 metadata={"available": False, "reason": reason, "inputs": MetadataValue.json(inputs)})
    split = {s: [e for e in episodes if e.meta["split"] == s] for s in ("train", "heldout")}

    def stack(eps):
        labels = [probe_labels(e, camera, size) for e in eps]
        return (np.concatenate([e.images for e in eps]), np.concatenate([lab["points"] for lab in labels]),
                np.concatenate([lab["closed"] for lab in labels]))

    def settled(eps) -> np.ndarray:  # frames whose fingers show the command
        return np.concatenate([fingers_show_command(e) for e in eps])

    images, points, closed = stack(split["train"])
    displaced_train = displaced_check = None
    if counterfactual_count(store, task):
        frames, check = displaced_frames(store, task)
        displaced_train = tuple(a[~check] for a in frames)
        displaced_check = tuple(a[check] for a in frames) if check.any() else None
    n_displaced = len(displaced_train[0]) if displaced_train else 0
    train_pairs = held_pairs = None
    if sweet_config.probe_finger_pairs:
        # the same frames re-rendered with the fingers in the other state: only the fingers tell them apart
        def per_episode(total: int, eps: list) -> int:
            return -(-total // len(eps))

        sim = make_env(get_task_spec(task), size)
        try:
            train_pairs = finger_swap_pairs(sim, split["train"],
                                            per_episode(sweet_config.probe_finger_pairs, split["train"]), camera,
                                            CLOSED_WIDTH, seed=0, progress=False)
            held_pairs = finger_swap_pairs(sim, split["heldout"],
                                           per_episode(max(1, sweet_config.probe_finger_pairs // 8), split["heldout"]),
                                           camera, CLOSED_WIDTH, seed=1, progress=False) if split["heldout"] else None
        finally:
            sim.close()
    context.log.info(f"{task}: task-state probe on {len(images)} real frames, {n_displaced} displaced ones "
                     f"({0 if displaced_check is None else len(displaced_check[0])} more held back to check it) and "
                     f"{0 if train_pairs is None else len(train_pairs['frames'])} finger-swapped pair frames, "
                     f"{sweet_config.torch_threads} torch thread(s)")
    probe_config = ProbeConfig(image_size=size, steps=sweet_config.probe_steps,
                               input_size=sweet_config.probe_input_size,
                               finger_crop_px=sweet_config.probe_finger_crop_px or None,
                               finger_steps=sweet_config.probe_finger_steps)
    model, losses = train_probe(images, points, closed, probe_config, log=context.log.info, displaced=displaced_train,
                                finger_pairs=None if train_pairs is None else
                                (train_pairs["frames"], train_pairs["points"], train_pairs["closed"]),
                                settled=np.concatenate([finger_reader_frames(e) for e in split["train"]]))
    held_episodes = split["heldout"] or split["train"]
    # the probe's own error on real held-out frames, and on those whose fingers show the command
    floor = task_state_error(model, *stack(held_episodes), size, settled=settled(held_episodes))
    displaced_floor = task_state_error(model, *displaced_check, size) if displaced_check else {}
    pairs_floor = task_state_error(model, held_pairs["frames"], held_pairs["points"], held_pairs["closed"],
                                   size) if held_pairs else {}
    with store.write(PROBE, task, inputs=inputs, code_version=version_of(context)) as tmp:
        save_probe(model, tmp)
        (tmp / PROBE_FLOOR_FILE).write_text(json.dumps(floor, indent=1))
        if displaced_floor:
            (tmp / PROBE_DISPLACED_FLOOR_FILE).write_text(
                json.dumps({**displaced_floor, "frames": len(displaced_check[0])}, indent=1))
        if pairs_floor:
            (tmp / PROBE_FINGER_PAIRS_FLOOR_FILE).write_text(
                json.dumps({**pairs_floor, "frames": len(held_pairs["frames"])}, indent=1))
    return MaterializeResult(
        data_version=DataVersion(store.data_version(PROBE, task)),
        metadata={"train_frames": len(images), "displaced_train_frames": n_displaced,
                  "final_loss": MetadataValue.float(float(np.mean(losses[-50:]))),
                  **{f"heldout_real_{k}": MetadataValue.float(float(v)) for k, v in floor.items()},
                  **{f"heldback_displaced_{k}": MetadataValue.float(v) for k, v in displaced_floor.items()},
                  **{f"heldout_finger_pairs_{k}": MetadataValue.float(v) for k, v in pairs_floor.items()},
                  "inputs": MetadataValue.json(inputs)},
    )


def _train_config(steps: int, batch_size: int, lr: float, seed: int, **extra) -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=batch_size, lr=lr, seed=seed,
                       checkpoint_every=max(1, min(100, steps)), **extra)


@asset(
    name=BASE, pool=TRAINING_POOL,
    deps=[EPISODES, ANNOTATIONS], code_version=BASE_CODE_VERSION, group_name="planner", kinds={"pytorch"},
    description="The planner backend's base editor. kontext-tiny: FluxTransformer2DModel with in-context condition "
    "tokens, rectified flow, trained from scratch on temporally related frame pairs of all training episodes, all "
    "tasks. flux-kontext: FLUX.1-Kontext-dev from the configured local directory (checked, fingerprinted, not "
    "trained here).",
)
def planner_base(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    sweet_config = sweet_config.reads(BASE)
    torch.set_num_threads(sweet_config.torch_threads)
    backend = make_backend("planner", sweet_config.planner_backend, sweet_config.planner_backend_settings())
    backend.check_weights()
    inputs = all_task_inputs(store, [EPISODES, ANNOTATIONS])
    samplers = []
    for task in TASK_NAMES:
        episodes, annotations, meta = load_task_data(store, task)
        samplers.append(FramePairSampler(episodes, annotations, camera_matrix_of(meta),
                                         arrow_dropout=sweet_config.arrow_dropout))
    cfg = _train_config(sweet_config.planner_base_steps, sweet_config.planner_batch_size, sweet_config.planner_lr,
                        sweet_config.planner_seed)
    ckpt = checkpoints_dir(store, BASE) / run_key(inputs, cfg.seed, cfg.steps, cfg.batch_size, cfg.lr,
                                                   *_backend_run_settings(sweet_config))
    summary = backend.train_base(MixedSampler(samplers).sample, cfg, ckpt, log=context.log.info)
    return training_result(context, store, BASE, None, inputs, summary, backend.save_base,
                           backend.parameter_counts() if backend.trains_base else None,
                           extra_metadata={"backend": backend.name})


def _backend_run_settings(sweet_config) -> tuple:
    return backend_run_settings(sweet_config.planner_backend, "kontext-tiny", sweet_config.planner_options,
                                sweet_config.planner_image_size, sweet_config.device)


@asset(
    name=LORA, pool=TRAINING_POOL,
    deps=[BASE, ARROWS, COUNTERFACTUALS], code_version=LORA_CODE_VERSION, group_name="planner",
    kinds={"pytorch", "peft"},
    description="Planner LoRA (peft, rank 32, DiT attention and MLP projections) fine-tuned on the annotated "
    "keyframe transitions of all tasks with arrow dropout; kontext-tiny also keeps the exemplar bank of those "
    "transitions (plus the counterfactual exemplars, which it does not train on) and the retrieval strength its "
    "edits start from.",
)
def planner_lora(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    sweet_config = sweet_config.reads(LORA)
    torch.set_num_threads(sweet_config.torch_threads)
    backend = make_backend("planner", sweet_config.planner_backend, sweet_config.planner_backend_settings(lora=True))
    backend.check_weights()
    strength = sweet_config.planner_retrieval_strength
    if (strength or sweet_config.planner_cue_retrieval_px) and not backend.supports_retrieval:
        raise ValueError(f"planner_retrieval_strength = {strength}, planner_cue_retrieval_px = "
                         f"{sweet_config.planner_cue_retrieval_px}: backend {backend.name} has no retrieval-"
                         "initialised editing; set both to 0")
    keep_px, keep_on = sweet_config.planner_keep_gripper_px, sweet_config.planner_keep_window_on
    if keep_px and not (backend.supports_retrieval and sweet_config.planner_cue_retrieval_px):
        raise ValueError(f"planner_keep_gripper_px = {keep_px} keeps the keyframe retrieved by the cue; it needs "
                         "planner_cue_retrieval_px > 0 and a backend with retrieval")
    inputs = {BASE: store.data_version(BASE, None), **all_task_inputs(store, [ARROWS])}
    # the counterfactual exemplars join the bank only (no weight depends on them), so they are the artifact's
    # inputs but not its training run's: new ones re-save the finished run with the new bank
    bank_inputs = all_task_inputs(store, [COUNTERFACTUALS]) if backend.supports_retrieval else {}
    triplets = {t: load_task_triplets(store, t) for t in TASK_NAMES}
    fraction = sweet_config.planner_retrieval_fraction
    if fraction and not strength:
        raise ValueError(f"planner_retrieval_fraction = {fraction} trains for retrieval-initialised edits; it needs "
                         "planner_retrieval_strength > 0")
    # retrieval-path samples start from the keyframe retrieval would give them, cue-aware like the planner
    cue_radius = sweet_config.planner_cue_retrieval_px / sweet_config.planner_image_size
    samplers = [TransitionSampler(*triplets[t], arrow_dropout=sweet_config.arrow_dropout, retrieval_fraction=fraction,
                                  retrieval_strength=strength, cue_retrieval_radius=cue_radius) for t in TASK_NAMES]
    cfg = _train_config(sweet_config.planner_lora_steps, sweet_config.planner_batch_size, sweet_config.lora_lr,
                        sweet_config.planner_seed + 1, warmup=20)
    # without retrieval-path training the retrieval strength and cue radius only travel with the LoRA (they
    # change no weight): a new one re-saves the finished run instead of retraining it; with it they shape the
    # training, so they key the run
    path = (fraction, strength, sweet_config.planner_cue_retrieval_px) if fraction else ()
    lora_options = sweet_config.planner_lora_options
    path += (json.dumps(lora_options, sort_keys=True),) if lora_options else ()
    ckpt = checkpoints_dir(store, LORA) / run_key(inputs, cfg.seed, cfg.steps, cfg.batch_size, cfg.lr,
                                                   *_backend_run_settings(sweet_config), *path)
    summary = backend.train_lora(store.path(BASE, None), MixedSampler(samplers).sample, cfg, ckpt,
                                 log=context.log.info)
    # the exemplar bank = the LoRA's own training transitions, kept for retrieval-initialised edits
    bank = exemplar_bank(store) if backend.supports_retrieval else None
    if bank is not None:
        counterfactuals = sum(counterfactual_count(store, t) for t in TASK_NAMES)
        context.log.info(f"exemplar bank: {len(bank) - counterfactuals} training transitions + {counterfactuals} "
                         f"counterfactual exemplars, retrieval strength {strength}")

    # cue-aware retrieval, like the strength, changes no weight and travels with the LoRA
    radius = sweet_config.planner_cue_retrieval_px / sweet_config.planner_image_size if bank is not None else 0.0

    # the kept gripper window (checked above), like the radius, changes no weight and travels with the LoRA
    def save(directory) -> None:
        backend.save_lora(directory, bank, strength, radius, keep_px, keep_on)

    return training_result(context, store, LORA, None, {**inputs, **bank_inputs}, summary, save,
                           backend.parameter_counts(),
                           extra_metadata={"backend": backend.name, "retrieval_strength": strength,
                                           "cue_retrieval_px": sweet_config.planner_cue_retrieval_px,
                                           "keep_gripper_px": keep_px,
                                           "keep_window_on": keep_on,
                                           **({"exemplars": len(bank)} if bank is not None else {})})


@asset(
    name=EDITS, pool=INFERENCE_POOL,
    partitions_def=task_partitions, deps=[LORA, ARROWS, EPISODES, PROBE], code_version=EDITS_CODE_VERSION,
    group_name="planner", kinds={"pytorch"},
    description="For every ground-truth transition: the planner's single-step edit from the real source keyframe "
    "(with and without the cue); for every episode: the full successive plan from its first frame. Stored with "
    "the LoRA data version, seed, prompt and cue. Held-out keyframe metrics (with identity and "
    "nearest-training-keyframe baselines) in the metadata.",
)
def edited_targets(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    from safetensors.numpy import save_file

    task = context.partition_key
    sweet_config = sweet_config.reads(EDITS)
    spec = get_task_spec(task)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {LORA: store.data_version(LORA, None), **store.input_versions([ARROWS, EPISODES, PROBE], task)}
    # the materialised planner, by the backend that wrote it (retrieval strength: the one stored with the LoRA)
    planner = load_planner(*planner_dirs(store), device=sweet_config.device)
    arrays, infos = load_task_triplets(store, task)
    episodes, annotations, meta = load_task_data(store, task)
    size = meta["image_size"]
    seed = sweet_config.planner_seed
    cues = [ArrowCue.of_transition(i) for i in infos]
    prompts = [i.prompt for i in infos]
    # a training transition's edit must not retrieve its own episode's keyframes (that would be the truth)
    own = {"exclude_episodes": [i.episode_index if i.split == "train" else None for i in infos]} \
        if planner.retrieval_strength else {}
    t0 = time.perf_counter()
    with_arrow = planner.edit_batch(arrays["source_frames"], prompts, cues, seed=seed, **own)
    language_only = planner.edit_batch(arrays["source_frames"], prompts, [None] * len(infos), seed=seed, **own)
    edit_seconds = (time.perf_counter() - t0) / (2 * len(infos))
    context.log.info(f"{task}: {2 * len(infos)} single-step edits, {edit_seconds:.3f} s each")
    # full successive plans from each episode's first frame, cues from the annotations
    by_index = {e.meta["episode_index"]: e for e in episodes}
    plan_steps = [from_annotation(a) for a in annotations]
    t0 = time.perf_counter()
    own = {"exclude_episodes": [a.episode_index if by_index[a.episode_index].meta["split"] == "train" else None
                                for a in annotations]} if planner.retrieval_strength else {}
    plans = plan_batch(planner, np.stack([by_index[a.episode_index].images[0] for a in annotations]), plan_steps,
                       seed=seed, **own)
    plan_seconds = (time.perf_counter() - t0) / len(plans)
    context.log.info(f"{task}: {len(plans)} plans, {plan_seconds:.3f} s each")

    # held-out metrics: truth from the episodes (camera projection, finger width) at the end frames
    probe = load_probe(store.path(PROBE, task))
    rows = []
    held = []
    for split in ("heldout", "unseen"):  # seen-scene held-out episodes, then the unseen-scene ones
        held_out = HeldOutSet(arrays, infos, episodes, camera_matrix_of(meta), size, split=split)
        if not len(held_out):
            continue
        held = held or held_out.indices
        # the single-step rows are the batch edits above (one noise draw for every transition)
        predictions = {f"{planner.name}+arrow": with_arrow[held_out.indices],
                       f"{planner.name} (language only)": language_only[held_out.indices],
                       **held_out.baselines()}
        if planner.retrieval_strength:  # the ablation: the same editor sampling from pure noise (the paper's)
            predictions[f"{planner.name}+arrow (from noise)"] = held_out.edits(planner.without_retrieval(), seed)
        rows += held_out.score(predictions, probe, LpipsScorer(sweet_config.lpips_weights), task=task)
    with store.write(EDITS, task, inputs=inputs, code_version=version_of(context)) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in {
            "single_step_with_arrow": with_arrow, "single_step_language_only": language_only,
            "plans": np.stack([np.stack(p) for p in plans])}.items()}, str(tmp / EDITS_FILE))
        records = [{"triplet": k, "episode_index": i.episode_index, "step": i.step, "split": i.split,
                    "prompt": i.prompt, "arrow": [i.start_point, i.end_point, i.gripper_transition, i.cue],
                    "seed": seed, "lora_data_version": inputs[LORA], "backend": planner.name,
                    "retrieval_strength": planner.retrieval_strength} for k, i in enumerate(infos)]
        (tmp / EDITS_INDEX_FILE).write_text(json.dumps({"single_step": records, "plans": [
            {"episode_index": a.episode_index, "seed": seed, "retrieval_strength": planner.retrieval_strength,
             "steps": [[s.prompt, s.arrow and list(
                s.arrow.__dict__.values())] for s in st]} for a, st in zip(annotations, plan_steps)]}, indent=1))
        (tmp / METRICS_FILE).write_text(json.dumps(rows, indent=1))
        k = held[0] if held else 0
        row = [a.episode_index for a in annotations].index(infos[k].episode_index)
        ep_plan = plans[row]
        # the truth at this episode's own keyframes
        gt = [by_index[infos[k].episode_index].images[j] for j in annotations[row].keyframe_indices]
        strip = np.concatenate([keyframe_strip(gt, [f"gt k{j}" for j in range(len(gt))]),
                                keyframe_strip(ep_plan, [f"plan k{j}" for j in range(len(ep_plan))])], 0)
        preview = preview_metadata(strip, tmp / "preview.png")
    table = "| split | method | MSE | PSNR | SSIM | task-state px | gripper agree |\n|---|---|---|---|---|---|---|\n" \
        + "".join(f"| {r['split']} | {r['method']} | {r['mse']:.4f} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
        f"{metric_cell(r.get('task_state_error'))} | "
        f"{metric_cell(r.get('gripper_state_agreement'))} |\n" for r in rows)
    return MaterializeResult(
        data_version=DataVersion(store.data_version(EDITS, task)),
        metadata={"single_step_edits": 2 * len(infos), "plans": len(plans), "horizon": spec.editing_horizon,
                  "backend": planner.name, "seconds_per_edit": MetadataValue.float(round(edit_seconds, 4)),
                  "seconds_per_plan": MetadataValue.float(round(plan_seconds, 4)),
                  "heldout_metrics": MetadataValue.md(table), "inputs": MetadataValue.json(inputs), **preview},
    )
