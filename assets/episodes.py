"""Stage 1: raw episodes for one task, as a LeRobotDataset: scripted-expert demonstrations in robosuite
(the default), or the task's configured source (robomimic HDF5, a LeRobot directory, MCAP logs, a
`sweet import` output; sweet_pipeline.data.sources)."""


import hashlib
import json
import time
from dataclasses import asdict

import numpy as np
from dagster import (
    AllPartitionMapping,
    AssetCheckResult,
    AssetCheckSeverity,
    AssetCheckSpec,
    AssetDep,
    AssetExecutionContext,
    DataVersion,
    Failure,
    MaterializeResult,
    MetadataValue,
    asset,
)

from resources import HELD_OUT_SEED_BASE, UNSEEN_SEED_BASE, ArtifactStore, SweetConfig
from resources.artifacts import DATASET_DIR, EPISODES, RECORDINGS
from resources.metadata import preview_metadata, renderer_retry_policy, version_of
from resources.partitions import task_partitions
from resources.pools import SIMULATION_POOL
from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta, update_sweet_meta, write_episodes
from sweet_pipeline.data.sources import in_split_order, read_source
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.sim.collect import CollectionStats, EpisodeJournal, Quota, collect_expert_episodes
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.tasks import get_task_spec

ASSET = EPISODES
CODE_VERSION = "episodes-8"  # 8: full-speed Can expert; 7: configured sources, unseen-scene split


def episode_integrity(episodes, lengths: list[int]) -> tuple[bool, dict]:
    """Frame counts match what was recorded; no blank frames (a broken renderer gives flat images)."""
    counts_ok = [len(e) for e in episodes] == lengths and all(e.images.shape[0] == len(e) for e in episodes)
    min_std = min(float(e.images.reshape(len(e), -1).std(axis=1).min()) for e in episodes)
    blank_ok = min_std > 3.0
    return counts_ok and blank_ok, {"frame_counts_match": counts_ok, "min_frame_std": round(min_std, 2)}


def _check_written(tmp, task: str, lengths: list[int]) -> tuple[bool, dict, dict]:
    """Re-read what was written; refuse it (blocking, before the switch: the last good episodes stay in
    place) when it fails the integrity check; else the check's metadata and a preview strip."""
    episodes = read_episodes(tmp / DATASET_DIR, task)
    passed, check_meta = episode_integrity(episodes, lengths)
    if not passed:
        raise Failure(description=f"{task}: the written episodes fail their integrity check; the last good "
                      "artifact is kept", metadata=check_meta)
    first = episodes[0]
    picks = np.linspace(0, len(first) - 1, 5).astype(int)
    preview = preview_metadata(keyframe_strip([first.images[i] for i in picks], [f"t={i}" for i in picks]),
                               tmp / "preview.png")
    return passed, check_meta, preview


@asset(
    retry_policy=renderer_retry_policy(),
    pool=SIMULATION_POOL,
    name=ASSET,
    partitions_def=task_partitions,
    code_version=CODE_VERSION,
    group_name="data",
    kinds={"robosuite", "lerobot"},
    # every imported recording (any partition) may feed a task whose source is `recordings`
    deps=[AssetDep(RECORDINGS, partition_mapping=AllPartitionMapping())],
    check_specs=[AssetCheckSpec("episode_integrity", asset=ASSET, blocking=True,
                                description="frame counts match the recorded steps; no blank frames")],
    description="Successful scripted-expert demonstrations (agentview RGB, proprio, actions, sim states, "
    "phases, seeds) for one task, written with lerobot's LeRobotDataset writer.",
)
def raw_episodes(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(EPISODES)
    source = sweet_config.source_for(task)
    if source.kind != "scripted":
        return _from_source(context, sweet_config, store, source)
    spec = get_task_spec(task)
    sim = make_env(spec, sweet_config.image_size)
    stats = CollectionStats()
    quotas = [Quota("train", sweet_config.seed_base, sweet_config.episodes_for(task)),
              Quota("heldout", HELD_OUT_SEED_BASE, sweet_config.heldout_per_task),
              Quota("unseen", UNSEEN_SEED_BASE, sweet_config.unseen_per_task, scene=sweet_config.unseen_scene)]
    quotas = [q for q in quotas if q.episodes]
    total = sum(q.episodes for q in quotas)
    # finished attempts outlive a killed or failed run; a rerun of the same setup replays them
    setup = {"code_version": version_of(context), "quotas": [asdict(q) for q in quotas],
             "noise_std": sweet_config.expert_noise, "image_size": sweet_config.image_size,
             "max_attempts_factor": sweet_config.max_attempts_factor}
    journal_key = hashlib.sha256(json.dumps(setup, sort_keys=True).encode()).hexdigest()[:16]
    journal = EpisodeJournal(store.journal_dir(ASSET, task, journal_key))
    if len(journal):
        context.log.info(f"{task}: resuming a collection: {len(journal)} finished attempts in {journal.directory}")
    episodes_in = collect_expert_episodes(sim, quotas, stats, noise_std=sweet_config.expert_noise,
                                          max_attempts_factor=sweet_config.max_attempts_factor, log=context.log.info,
                                          journal=journal)

    started = time.perf_counter()
    try:
        passed, check_meta, preview = _write_collected(context, store, task, spec, sim, sweet_config, stats,
                                                       episodes_in, total)
    except Failure:
        store.drop_journals(ASSET, task)  # a refused collection would be refused again from its journal
        raise
    store.drop_journals(ASSET, task)
    sim.close()
    elapsed = time.perf_counter() - started
    success_rate = stats.kept / stats.attempts
    version = store.data_version(ASSET, task)
    size_mb = sum(p.stat().st_size for p in store.path(ASSET, task).rglob("*") if p.is_file()) / 1e6
    return MaterializeResult(
        data_version=DataVersion(version),
        metadata={
            "episodes": stats.kept,
            "heldout_episodes": stats.splits.count("heldout"),
            "unseen_episodes": stats.splits.count("unseen"),
            "unseen_scene": sweet_config.unseen_scene if sweet_config.unseen_per_task else "none",
            "attempts": stats.attempts,
            "attempts_from_journal": stats.resumed,
            "expert_success_rate": MetadataValue.float(round(success_rate, 4)),
            "frames": int(sum(stats.lengths)),
            "mean_episode_steps": MetadataValue.float(float(np.mean(stats.lengths))),
            "image_size": sweet_config.image_size,
            "episodes_per_minute": MetadataValue.float(round(60 * stats.kept / max(elapsed, 1e-9), 2)),
            "simulate_seconds": MetadataValue.float(round(stats.sim_seconds, 1)),
            "render_seconds": MetadataValue.float(round(stats.render_seconds, 1)),
            "size_mb": MetadataValue.float(round(size_mb, 2)),
            "path": MetadataValue.path(str(store.path(ASSET, task) / DATASET_DIR)),
            "data_version": version,
            **preview,
        },
        check_results=[
            AssetCheckResult(check_name="episode_integrity", passed=passed, metadata=check_meta,
                             severity=AssetCheckSeverity.ERROR)
        ],
    )


def _write_collected(context: AssetExecutionContext, store: ArtifactStore, task: str, spec, sim, sweet_config,
                     stats: CollectionStats, episodes_in, total: int) -> tuple[bool, dict, dict]:
    """Write the collected episodes as a new version (the collection runs as they are written), refuse a
    short collection, and check what was written."""
    with store.write(ASSET, task, code_version=version_of(context)) as tmp:
        write_episodes(episodes_in, tmp / DATASET_DIR, repo_id=f"sweet/{task}", task_text=spec.task_text,
                       extra_meta={"task": task, "camera_matrix": sim.camera_matrix(),
                                   "image_size": sweet_config.image_size, "camera": "agentview"})
        if stats.kept < total:
            raise Failure(f"{task}: only {stats.kept} successful episodes in {stats.attempts} attempts")
        # held-out episodes (seeds from HELD_OUT_SEED_BASE) are never used for training
        update_sweet_meta(tmp / DATASET_DIR, success_rate=stats.kept / stats.attempts, attempts=stats.attempts,
                          seeds=stats.seeds, splits=stats.splits, scenes=stats.scenes)
        return _check_written(tmp, task, stats.lengths)


def _from_source(context: AssetExecutionContext, sweet_config, store: ArtifactStore, source) -> MaterializeResult:
    """Episodes of a configured source, split (train / heldout / unseen) and written like the experts'."""
    task = context.partition_key
    spec = get_task_spec(task)
    started = time.perf_counter()
    datasets = None
    if source.kind == "recordings":  # every imported recording of this task, in name order
        datasets = [store.path(RECORDINGS, name) / DATASET_DIR for name in store.partitions(RECORDINGS)]
        datasets = [d for d in datasets if read_sweet_meta(d).get("task") == task]
    try:
        read = read_source(source, spec, sweet_config.image_size, sweet_config.heldout_per_task, log=context.log.info,
                           datasets=datasets)
    except ValueError as exc:  # InputError included: the run log shows the named error, not a traceback
        raise Failure(description=f"{task}: {source.kind} source {source.path}: {exc}") from exc
    episodes = in_split_order(read)
    lengths = [len(e) for e in episodes]
    with store.write(ASSET, task, code_version=version_of(context)) as tmp:
        # write_episodes records each episode's split (and scene) in meta/sweet.json beside its source
        write_episodes(episodes, tmp / DATASET_DIR, repo_id=f"sweet/{task}", task_text=spec.task_text,
                       extra_meta={"task": task, "image_size": sweet_config.image_size, "camera_matrix": None,
                                   **read.meta})
        passed, check_meta, preview = _check_written(tmp, task, lengths)
    version = store.data_version(ASSET, task)
    counts = read.meta["split_counts"]
    return MaterializeResult(
        data_version=DataVersion(version),
        metadata={
            "source": source.kind,
            "source_path": MetadataValue.path(str(source.path)),
            "source_files": MetadataValue.json(read.meta["source_files"]),
            "simulated": read.meta["simulated"],
            "episodes": counts["train"],
            "heldout_episodes": counts["heldout"],
            "unseen_episodes": counts["unseen"],
            "frames": int(sum(lengths)),
            "mean_episode_steps": MetadataValue.float(float(np.mean(lengths))),
            "image_size": sweet_config.image_size,
            "camera_calibrated": read.meta.get("camera_matrix") is not None,
            "read_seconds": MetadataValue.float(round(time.perf_counter() - started, 1)),
            "path": MetadataValue.path(str(store.path(ASSET, task) / DATASET_DIR)),
            "data_version": version,
            **preview,
        },
        check_results=[AssetCheckResult(check_name="episode_integrity", passed=passed, metadata=check_meta,
                                        severity=AssetCheckSeverity.ERROR)],
    )
