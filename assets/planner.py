"""Stage 4: the image-editing planner: task-state probe, base editor, planner LoRA, edited targets."""

import hashlib
import json
import time

import numpy as np
import torch
from dagster import AssetExecutionContext, DataVersion, Failure, MaterializeResult, MetadataValue, asset

from assets.annotations import ANNOTATIONS_FILE
from assets.annotations import ASSET as ANNOTATIONS
from assets.arrow_frames import ASSET as ARROWS
from assets.episodes import ASSET as EPISODES
from assets.episodes import DATASET_DIR
from assets.metadata import preview_metadata
from assets.partitions import task_partitions
from resources import ArtifactStore, SweetConfig
from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta
from sweet_pipeline.evaluation.keyframe_eval import metric_rows, nearest_training_keyframe
from sweet_pipeline.evaluation.metrics import LpipsScorer
from sweet_pipeline.evaluation.probe import (
    ProbeConfig,
    load_probe,
    probe_labels,
    save_probe,
    task_state_error,
    train_probe,
    transition_truth,
)
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.keyframes.triplets import load_triplets
from sweet_pipeline.planner.arrow_providers import from_annotation
from sweet_pipeline.planner.base import ArrowCue, plan_batch
from sweet_pipeline.planner.data import FramePairSampler, MixedSampler, TransitionSampler
from sweet_pipeline.planner.exemplars import ExemplarBank
from sweet_pipeline.planner.kontext_tiny import KontextTiny, KontextTinyConfig
from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import (
    KontextTinyPlanner,
    add_lora,
    load_base,
    save_base,
    save_lora,
)
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import TrainConfig, train_editor
from sweet_pipeline.tasks import TASK_NAMES, get_task_spec

PROBE, BASE, LORA, EDITS = "task_state_probe", "planner_base", "planner_lora", "edited_targets"
# edits-2: contiguous arrays (edits-1 stored permuted views, which safetensors wrote scrambled);
# edits-3: + the from-noise ablation row, the retrieval strength in the records, and training transitions
# edited without retrieving their own episode's keyframes
EDITS_CODE_VERSION = "edits-3"
LORA_CODE_VERSION = "lora-3"  # 2: + exemplar bank and retrieval strength; 3: + the exemplars' episode indices


def _checkpoints(store: ArtifactStore, name: str):
    # training checkpoints live outside the atomic artifact dir, so a killed run resumes from them
    path = store.path(name, None).parent / "_checkpoints"
    path.mkdir(parents=True, exist_ok=True)
    return path


def run_key(inputs: dict[str, str], *settings) -> str:
    """Name of a training run's checkpoint directory: a hash of every input data version and the
    settings, so a resumed checkpoint is always one of the same data (new data = a new run)."""
    blob = json.dumps([sorted(inputs.items()), [str(s) for s in settings]])
    return "run-" + hashlib.sha1(blob.encode()).hexdigest()[:16]


def _loss_plot(losses: list[float]) -> np.ndarray:
    import cv2

    h, w = 160, 400
    img = np.full((h, w, 3), 255, np.uint8)
    y = np.log10(np.maximum(np.convolve(losses, np.ones(20) / 20, mode="valid") if len(losses) > 20 else losses, 1e-6))
    lo, hi = float(y.min()), float(y.max()) + 1e-9
    pts = np.stack([np.linspace(5, w - 5, len(y)), h - 10 - (y - lo) / (hi - lo) * (h - 30)], 1).astype(np.int32)
    cv2.polylines(img, [pts], False, (30, 90, 200), 1, cv2.LINE_AA)
    cv2.putText(img, f"log10 loss {hi:.2f} .. {lo:.2f}", (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return img


@asset(
    name=PROBE, partitions_def=task_partitions, deps=[EPISODES], code_version="probe-3", group_name="planner",
    kinds={"pytorch"},
    description="Small CNN reading gripper and object image positions and gripper closed/open from a frame, "
    "trained on real training-split frames; scores generated keyframes on task state.",
)
def task_state_probe(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = store.input_versions([EPISODES], task)
    root = store.path(EPISODES, task) / DATASET_DIR
    meta = read_sweet_meta(root)
    camera, size = np.asarray(meta["camera_matrix"]), meta["image_size"]
    episodes = read_episodes(root, task)
    split = {s: [e for e in episodes if e.meta["split"] == s] for s in ("train", "heldout")}

    def stack(eps):
        labels = [probe_labels(e, camera, size) for e in eps]
        return (np.concatenate([e.images for e in eps]), np.concatenate([lab["points"] for lab in labels]),
                np.concatenate([lab["closed"] for lab in labels]))

    images, points, closed = stack(split["train"])
    model, losses = train_probe(images, points, closed, ProbeConfig(image_size=size, steps=sweet_config.probe_steps),
                                log=context.log.info)
    held = stack(split["heldout"] or split["train"])
    floor = task_state_error(model, *held, size)  # the probe's own error on real held-out frames
    with store.write(PROBE, task, inputs=inputs, code_version="probe-3") as tmp:
        save_probe(model, tmp)
        (tmp / "heldout_real_frames.json").write_text(json.dumps(floor, indent=1))
    return MaterializeResult(
        data_version=DataVersion(store.data_version(PROBE, task)),
        metadata={"train_frames": len(images), "final_loss": MetadataValue.float(float(np.mean(losses[-50:]))),
                  **{f"heldout_real_{k}": MetadataValue.float(v) for k, v in floor.items()},
                  "inputs": MetadataValue.json(inputs)},
    )


def _load_task_data(store: ArtifactStore, task: str):
    root = store.path(EPISODES, task) / DATASET_DIR
    meta = read_sweet_meta(root)
    episodes = read_episodes(root, task)
    _, annotations = load_annotations(store.path(ANNOTATIONS, task) / ANNOTATIONS_FILE)
    return episodes, annotations, meta


def _all_inputs(store: ArtifactStore, names: list[str]) -> dict[str, str]:
    return {f"{n}[{t}]": store.data_version(n, t) for n in names for t in TASK_NAMES}


def _require_cpu_backend(sweet_config: SweetConfig) -> None:
    # flux-kontext trains through FluxKontextPlanner.train on a GPU with a local FLUX.1-Kontext-dev;
    # its asset wiring is not built yet, so say so instead of silently training kontext-tiny
    if sweet_config.planner_backend != "kontext-tiny":
        raise Failure(f"planner_backend={sweet_config.planner_backend!r}: only kontext-tiny is wired into the asset "
                      "graph; use sweet_pipeline.planner.flux_kontext directly on a GPU machine")


def _model_config(sweet_config: SweetConfig) -> KontextTinyConfig:
    return KontextTinyConfig(image_size=sweet_config.planner_image_size,
                             patch_size=16 if sweet_config.planner_image_size >= 128 else 8,
                             num_inference_steps=sweet_config.planner_inference_steps)


@asset(
    name=BASE, deps=[EPISODES, ANNOTATIONS], code_version="base-1", group_name="planner", kinds={"pytorch"},
    description="kontext-tiny base editor (FluxTransformer2DModel, in-context condition tokens, rectified flow) "
    "trained from scratch on temporally related frame pairs of all training episodes, all tasks.",
)
def planner_base(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    _require_cpu_backend(sweet_config)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = _all_inputs(store, [EPISODES, ANNOTATIONS])
    samplers = []
    for task in TASK_NAMES:
        episodes, annotations, meta = _load_task_data(store, task)
        samplers.append(FramePairSampler(episodes, annotations, np.asarray(meta["camera_matrix"]),
                                         arrow_dropout=sweet_config.arrow_dropout))
    model = KontextTiny(_model_config(sweet_config))
    cfg = TrainConfig(steps=sweet_config.planner_base_steps, batch_size=sweet_config.planner_batch_size,
                      lr=sweet_config.planner_lr, seed=sweet_config.planner_seed,
                      checkpoint_every=max(1, min(100, sweet_config.planner_base_steps)))
    ckpt = _checkpoints(store, BASE) / run_key(inputs, sweet_config.planner_seed, cfg.steps, cfg.batch_size, cfg.lr)
    return _train_and_store(context, store, BASE, "base-1", model, MixedSampler(samplers), cfg, ckpt, inputs, save_base)


def _train_and_store(context, store: ArtifactStore, name: str, code_version: str, model, sampler, cfg: TrainConfig,
                     checkpoint_dir, inputs: dict, save, extra_metadata: dict | None = None) -> MaterializeResult:
    """Train (resuming from ``checkpoint_dir``), store the weights atomically with the loss curve."""
    text = MiniLMTextEncoder(max_tokens=model.config.text_tokens)
    summary = train_editor(model, sampler.sample, text, cfg, checkpoint_dir, log=context.log.info)
    with store.write(name, None, inputs=inputs, code_version=code_version) as tmp:
        save(model, tmp)
        (tmp / "training.json").write_text(json.dumps(summary))
        preview = preview_metadata(_loss_plot(summary["losses"]), tmp / "loss.png")
    return MaterializeResult(
        data_version=DataVersion(store.data_version(name, None)),
        metadata={"steps": summary["steps_done"], "resumed_from": summary["resumed_from"],
                  "train_seconds": MetadataValue.float(round(summary["total_seconds"], 1)),
                  "final_loss": MetadataValue.float(float(np.mean(summary["losses"][-50:]))),
                  "parameters": sum(p.numel() for p in model.parameters()),
                  "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
                  "inputs": MetadataValue.json(inputs), **preview, **(extra_metadata or {})},
    )


@asset(
    name=LORA, deps=[BASE, ARROWS], code_version=LORA_CODE_VERSION, group_name="planner", kinds={"pytorch", "peft"},
    description="Planner LoRA (peft, rank 32, DiT attention and MLP projections) fine-tuned on the annotated "
    "keyframe transitions of all tasks with arrow dropout, with the exemplar bank of those transitions and the "
    "retrieval strength its edits start from.",
)
def planner_lora(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    _require_cpu_backend(sweet_config)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {BASE: store.data_version(BASE, None), **_all_inputs(store, [ARROWS])}
    model = load_base(store.path(BASE, None))
    add_lora(model)
    samplers = [TransitionSampler(*load_triplets(store.path(ARROWS, t)), arrow_dropout=sweet_config.arrow_dropout)
                for t in TASK_NAMES]
    cfg = TrainConfig(steps=sweet_config.planner_lora_steps, batch_size=sweet_config.planner_batch_size,
                      lr=sweet_config.lora_lr, seed=sweet_config.planner_seed + 1, warmup=20,
                      checkpoint_every=max(1, min(100, sweet_config.planner_lora_steps)))
    ckpt = _checkpoints(store, LORA) / run_key(inputs, cfg.seed, cfg.steps, cfg.batch_size, cfg.lr)
    # the exemplar bank = the LoRA's own training transitions, kept for retrieval-initialised edits
    bank = ExemplarBank.concatenate([ExemplarBank.from_transitions(*load_triplets(store.path(ARROWS, t)))
                                     for t in TASK_NAMES])
    strength = sweet_config.planner_retrieval_strength

    def save(model, directory) -> None:
        save_lora(model, directory)
        bank.save(directory, strength)

    context.log.info(f"exemplar bank: {len(bank)} training transitions, retrieval strength {strength}")
    return _train_and_store(context, store, LORA, LORA_CODE_VERSION, model, MixedSampler(samplers), cfg, ckpt,
                            inputs, save, extra_metadata={"exemplars": len(bank), "retrieval_strength": strength})


def load_planner(store: ArtifactStore, sweet_config: SweetConfig) -> KontextTinyPlanner:
    """The materialised planner; its retrieval strength is the one stored with the LoRA."""
    return KontextTinyPlanner.from_pretrained(store.path(BASE, None), store.path(LORA, None),
                                              num_steps=sweet_config.planner_inference_steps)


FROM_NOISE = "kontext-tiny+arrow (from noise)"


def from_noise(planner: KontextTinyPlanner) -> KontextTinyPlanner:
    """The same editor without retrieval init: every edit sampled from pure noise."""
    return KontextTinyPlanner(planner.model, planner.text_encoder, num_steps=planner.num_steps,
                              batch_size=planner.batch_size)


@asset(
    name=EDITS, partitions_def=task_partitions, deps=[LORA, ARROWS, EPISODES, PROBE], code_version=EDITS_CODE_VERSION,
    group_name="planner", kinds={"pytorch"},
    description="For every ground-truth transition: the planner's single-step edit from the real source keyframe "
    "(with and without the cue); for every episode: the full successive plan from its first frame. Stored with "
    "the LoRA data version, seed, prompt and cue. Held-out keyframe metrics (with identity and "
    "nearest-training-keyframe baselines) in the metadata.",
)
def edited_targets(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    from safetensors.numpy import save_file

    task = context.partition_key
    spec = get_task_spec(task)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {LORA: store.data_version(LORA, None), **store.input_versions([ARROWS, EPISODES, PROBE], task)}
    planner = load_planner(store, sweet_config)
    arrays, infos = load_triplets(store.path(ARROWS, task))
    episodes, annotations, meta = _load_task_data(store, task)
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

    # held-out metrics: truth from the episodes (camera projection, finger width) at the end frames
    probe = load_probe(store.path(PROBE, task))
    held = [k for k, i in enumerate(infos) if i.split == "heldout"]
    train = [k for k, i in enumerate(infos) if i.split == "train"]
    rows = []
    if held:
        truth = transition_truth(episodes, [infos[k] for k in held], np.asarray(meta["camera_matrix"]), size)
        true_pts, true_closed = truth["end_points"], truth["end_closed"]
        nearest = nearest_training_keyframe(arrays["source_frames"][held], [infos[k].step for k in held],
                                            arrays["source_frames"][train], arrays["target_frames"][train],
                                            [infos[k].step for k in train])
        predictions = {"kontext-tiny+arrow": with_arrow[held], "kontext-tiny (language only)": language_only[held],
                       "identity": arrays["source_frames"][held], "nearest training keyframe": nearest}
        if planner.retrieval_strength:  # the ablation: the same editor sampling from pure noise (the paper's)
            predictions[FROM_NOISE] = from_noise(planner).edit_batch(
                arrays["source_frames"][held], [prompts[k] for k in held], [cues[k] for k in held], seed=seed)
        rows = metric_rows(predictions, arrays["target_frames"][held], true_pts, true_closed, probe, size,
                           LpipsScorer(sweet_config.lpips_weights), task=task, split="heldout")
    with store.write(EDITS, task, inputs=inputs, code_version=EDITS_CODE_VERSION) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in {
            "single_step_with_arrow": with_arrow, "single_step_language_only": language_only,
            "plans": np.stack([np.stack(p) for p in plans])}.items()}, str(tmp / "edits.safetensors"))
        records = [{"triplet": k, "episode_index": i.episode_index, "step": i.step, "split": i.split,
                    "prompt": i.prompt, "arrow": [i.start_point, i.end_point, i.gripper_transition, i.cue],
                    "seed": seed, "lora_data_version": inputs[LORA],
                    "retrieval_strength": planner.retrieval_strength} for k, i in enumerate(infos)]
        (tmp / "edits.json").write_text(json.dumps({"single_step": records, "plans": [
            {"episode_index": a.episode_index, "seed": seed, "retrieval_strength": planner.retrieval_strength,
             "steps": [[s.prompt, s.arrow and list(
                s.arrow.__dict__.values())] for s in st]} for a, st in zip(annotations, plan_steps)]}, indent=1))
        (tmp / "metrics.json").write_text(json.dumps(rows, indent=1))
        k = held[0] if held else 0
        row = [a.episode_index for a in annotations].index(infos[k].episode_index)
        ep_plan = plans[row]
        # the truth at this episode's own keyframes (the first annotation's indices mis-framed it)
        gt = [by_index[infos[k].episode_index].images[j] for j in annotations[row].keyframe_indices]
        strip = np.concatenate([keyframe_strip(gt, [f"gt k{j}" for j in range(len(gt))]),
                                keyframe_strip(ep_plan, [f"plan k{j}" for j in range(len(ep_plan))])], 0)
        preview = preview_metadata(strip, tmp / "preview.png")
    table = "| method | MSE | PSNR | SSIM | task-state px | gripper agree |\n|---|---|---|---|---|---|\n" + "".join(
        f"| {r['method']} | {r['mse']:.4f} | {r['psnr']:.2f} | {r['ssim']:.3f} | {r['task_state_error']:.2f} | "
        f"{r['gripper_state_agreement']:.2f} |\n" for r in rows)
    return MaterializeResult(
        data_version=DataVersion(store.data_version(EDITS, task)),
        metadata={"single_step_edits": 2 * len(infos), "plans": len(plans), "horizon": spec.editing_horizon,
                  "seconds_per_edit": MetadataValue.float(round(edit_seconds, 4)),
                  "seconds_per_plan": MetadataValue.float(round(plan_seconds, 4)),
                  "heldout_metrics": MetadataValue.md(table), "inputs": MetadataValue.json(inputs), **preview},
    )
