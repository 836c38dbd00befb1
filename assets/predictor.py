"""Stage 7: the goal-conditioned diffusion action predictor (lerobot DiffusionPolicy), one per task
and goal variant (Real / Gen / Mix)."""

import json
import shutil

import numpy as np
import torch
from dagster import (
    AssetExecutionContext,
    DataVersion,
    MaterializeResult,
    MetadataValue,
    MultiPartitionsDefinition,
    StaticPartitionsDefinition,
    asset,
)

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    MIXED,
    PREDICTOR,
    SNAPSHOTS_DIR,
    checkpoints_dir,
    load_training_set,
    predictor_key,
    run_key,
    save_training_summary,
)
from resources.metadata import loss_plot, preview_metadata, version_of
from resources.partitions import task_partitions
from resources.pools import TRAINING_POOL
from sweet_pipeline.predictor.configuration_goal_diffusion import VARIANTS
from sweet_pipeline.predictor.dataset import GoalChunkDataset
from sweet_pipeline.predictor.modeling_goal_diffusion import (
    PredictorTrainConfig,
    build_policy,
    save_predictor,
    train_predictor,
)

CODE_VERSION = "predictor-5"
variant_partitions = StaticPartitionsDefinition(list(VARIANTS))
predictor_partitions = MultiPartitionsDefinition({"task": task_partitions, "variant": variant_partitions})


def _ema_key(cfg: PredictorTrainConfig) -> tuple:
    # runs without EMA keep their pre-EMA run key, so their finished checkpoints stay valid
    return (f"ema{cfg.ema_power}",) if cfg.ema_power > 0 else ()


def _goal_strip(dataset: GoalChunkDataset, rows: int = 4) -> np.ndarray:
    """Rows of (a chunk's current frame, real goal, edited goal) exactly as the predictor's encoders get them
    (goal low-pass included), for intervals that have a kept edit, 2x enlarged."""
    seen, picked = set(), []
    for cid in dataset.edited_chunks:
        c = dataset.chunks[cid]
        if (c.episode, c.step) not in seen:
            seen.add((c.episode, c.step))
            picked.append(c)
        if len(picked) == rows:
            break
    strip = np.concatenate([np.concatenate([dataset.frames[c.episode][c.start],
                                            dataset.real_goal[(c.episode, c.step)],
                                            dataset.edited_goal[(c.episode, c.step)][0]], axis=1) for c in picked])
    return strip.repeat(2, 0).repeat(2, 1)


@asset(
    name=PREDICTOR, pool=TRAINING_POOL, partitions_def=predictor_partitions, deps=[MIXED], code_version=CODE_VERSION,
    group_name="predictor",
    kinds={"lerobot", "pytorch"},
    description="lerobot DiffusionPolicy conditioned on the current frame, proprioception and the interval's "
    "goal keyframe (separate ResNet-18 per image, from scratch), DDPM-trained on one goal variant of the mixed "
    "dataset; saved with lerobot's save_pretrained (policy + processors with normalisation stats).",
)
def trained_predictor(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    keys = context.partition_key.keys_by_dimension
    task, variant = keys["task"], keys["variant"]
    sweet_config = sweet_config.reads(PREDICTOR)
    torch.set_num_threads(sweet_config.torch_threads)
    inputs = {f"{MIXED}[{task}]": store.data_version(MIXED, task)}
    episodes, annotations, edited, stride = load_training_set(store, task)
    settings = sweet_config.predictor_for(task)
    cfg = sweet_config.predictor_training_for(task)
    dataset = GoalChunkDataset(episodes, annotations, settings, stride=stride, edited_goals=edited)
    pool = len(dataset.chunk_ids(variant)) if variant != "mix" else len(dataset)
    context.log.info(f"{task}/{variant}: {len(dataset)} chunks, {len(dataset.edited_chunks)} with an edited goal; "
                     f"training on {pool}")
    torch.manual_seed(cfg.seed)
    policy, pre, post = build_policy(settings, dataset.stats(), device=sweet_config.device)
    key = run_key(inputs, cfg.seed, cfg.steps, cfg.batch_size, cfg.lr, json.dumps(settings.training_json()),
                  *_ema_key(cfg))
    ckpt = checkpoints_dir(store, PREDICTOR) / f"{task}-{variant}-{key}"
    snapshot_steps = set(sweet_config.predictor_snapshot_steps) if variant in sweet_config.predictor_snapshot_variants \
        else set()
    snapshots = ckpt / SNAPSHOTS_DIR

    def snapshot(step: int) -> None:
        # intermediate policies for the success-vs-training-step curve (closed_loop_eval); a kill
        # after one is written keeps it, as it lives beside the resumable checkpoint
        if not (snapshots / f"step-{step:06d}").exists():
            tmp_dir = snapshots / f".step-{step:06d}.tmp"
            shutil.rmtree(tmp_dir, ignore_errors=True)
            save_predictor(tmp_dir, policy, pre, post, settings, extra={"task": task, "variant": variant,
                                                                        "step": step})
            tmp_dir.rename(snapshots / f"step-{step:06d}")

    summary = train_predictor(policy, pre, dataset, variant, cfg, ckpt, log=context.log.info,
                              snapshot_steps=snapshot_steps, on_snapshot=snapshot)
    with store.write(PREDICTOR, predictor_key(task, variant), inputs=inputs, code_version=version_of(context)) as tmp:
        save_predictor(tmp, policy, pre, post, settings, extra={"task": task, "variant": variant, "inputs": inputs})
        for step in sorted(snapshot_steps):
            if step < cfg.steps and (snapshots / f"step-{step:06d}").exists():
                shutil.copytree(snapshots / f"step-{step:06d}", tmp / SNAPSHOTS_DIR / f"step-{step:06d}")
        save_training_summary(tmp, summary)
        preview = preview_metadata(loss_plot(summary["losses"]), tmp / "loss.png")
        if dataset.edited_chunks:
            preview |= preview_metadata(_goal_strip(dataset), tmp / "goals.png", key="goals_seen_by_predictor")
    return MaterializeResult(
        data_version=DataVersion(store.data_version(PREDICTOR, predictor_key(task, variant))),
        metadata={"task": task, "variant": variant, "steps": cfg.steps, "batch_size": cfg.batch_size,
                  "ema_power": cfg.ema_power, "checkpoint_dir": str(ckpt),
                  "training_chunks": pool, "resumed_from": summary["resumed_from"],
                  "train_seconds": MetadataValue.float(round(summary["seconds"], 1)),
                  "final_loss": MetadataValue.float(float(np.mean(summary["losses"][-50:]))),
                  "parameters": sum(p.numel() for p in policy.parameters()),
                  "settings": MetadataValue.json(settings.to_json()), "inputs": MetadataValue.json(inputs),
                  **({"final_aux_state_loss": MetadataValue.float(float(np.mean(summary["aux_state_losses"][-50:])))}
                     if summary["aux_state_losses"] else {}),
                  **preview},
    )
