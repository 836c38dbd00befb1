"""Artifact names and formats in one place: every asset's name, the files inside its directory, and
typed loaders for what a downstream asset reads, so no asset module knows another's file names or
imports another asset module.

The store (``resources.artifact_store``) owns atomic writes and manifests; this module owns what is
inside an artifact directory.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from resources.artifact_store import ArtifactStore
from sweet_pipeline.data.lerobot_io import camera_matrix_of
from sweet_pipeline.tasks import TASK_NAMES

# asset names
RECORDINGS = "imported_recordings"
EPISODES = "raw_episodes"
ANNOTATIONS = "keyframe_annotations"
ARROWS = "arrow_frames"
PROBE = "task_state_probe"
BASE = "planner_base"
LORA = "planner_lora"
EDITS = "edited_targets"
VIDEO_MODEL = "video_baseline_model"
VIDEO = "video_baseline"
FILTERED = "filtered_edits"
MIXED = "mixed_dataset"
PREDICTOR = "trained_predictor"
PLANS = "evaluation_plans"
CLOSED_LOOP = "closed_loop_eval"
REPLAY = "replay_baseline"
REPORT = "evaluation_report"
CUE_CONTROL = "cue_controllability"
COUNTERFACTUALS = "counterfactual_exemplars"

# files inside artifact directories
DATASET_DIR = "dataset"  # raw_episodes: the LeRobotDataset
ANNOTATIONS_FILE = "annotations.json"
TRAINING_FILE = "training.json"  # every trained model: losses, seconds, steps
EDITS_FILE = "edits.safetensors"  # edited_targets: single-step edits and plans
EDITS_INDEX_FILE = "edits.json"
METRICS_FILE = "metrics.json"  # held-out keyframe metric rows (edited_targets, video_baseline)
LATENCY_FILE = "latency.json"
VIDEO_FILE = "video.safetensors"
VIDEO_INDEX_FILE = "index.json"
FILTER_FILE = "filter.json"
MIXED_INDEX_FILE = "mixed_dataset.json"
MIXED_GOALS_FILE = "edited_goals.safetensors"
MIXED_WRIST_FILE = "wrist_frames.safetensors"  # eye-in-hand frames, when the task's predictor observes them
SNAPSHOTS_DIR = "snapshots"  # trained_predictor: <artifact>/snapshots/step-NNNNNN, lerobot format
TRIALS_FILE = "trials.json"
SUCCESS_TABLE_FILE = "success_rates.json"
SUCCESS_CURVE_FILE = "success_curve.json"
PROBE_FLOOR_FILE = "heldout_real_frames.json"
PROBE_DISPLACED_FLOOR_FILE = "heldback_displaced_frames.json"
PROBE_FINGER_PAIRS_FLOOR_FILE = "heldout_finger_pairs.json"
CUE_CONTROL_FILE = "cue_control.json"  # cue_controllability: its rows, or why unavailable
COUNTERFACTUALS_FILE = "counterfactuals.json"  # counterfactual_exemplars: how many, how made, or why none
REUSE_FILE = "reuse.json"  # what an artifact's results depended on: a later run with the same reuses them


def predictor_key(task: str, variant: str) -> str:
    """The multi-partition key string Dagster uses ("lift|mix": dimensions in name order)."""
    return f"{task}|{variant}"


def checkpoints_dir(store: ArtifactStore, name: str) -> Path:
    """Training checkpoints live outside the atomic artifact dir, so a killed run resumes from them."""
    path = store.path(name, None).parent / "_checkpoints"
    path.mkdir(parents=True, exist_ok=True)
    return path


def run_key(inputs: dict[str, str], *settings) -> str:
    """Name of a training run's checkpoint directory: a hash of every input data version and the
    settings, so a resumed checkpoint is always one of the same data (new data = a new run)."""
    blob = json.dumps([sorted(inputs.items()), [str(s) for s in settings]])
    return "run-" + hashlib.sha1(blob.encode()).hexdigest()[:16]


def backend_run_settings(backend: str, default_backend: str, options: dict, image_size: int, device: str) -> tuple:
    """The backend part of a run key: empty for the default backend without options (its finished runs keep
    their keys), else everything that makes it a different model."""
    if backend == default_backend and not options:
        return ()
    return backend, json.dumps(options, sort_keys=True), image_size, device


def all_task_inputs(store: ArtifactStore, names: list[str]) -> dict[str, str]:
    """Data versions of per-task assets over every task (inputs of the all-task planner stages)."""
    return {f"{n}[{t}]": store.data_version(n, t) for n in names for t in TASK_NAMES}


def dataset_root(store: ArtifactStore, task: str) -> Path:
    return store.path(EPISODES, task) / DATASET_DIR


def load_episodes(store: ArtifactStore, task: str, with_images: bool = True):
    from sweet_pipeline.data.lerobot_io import read_episodes

    return read_episodes(dataset_root(store, task), task, with_images=with_images)


def load_dataset_meta(store: ArtifactStore, task: str) -> dict:
    from sweet_pipeline.data.lerobot_io import read_sweet_meta

    return read_sweet_meta(dataset_root(store, task))


def load_task_annotations(store: ArtifactStore, task: str, lengths: dict[int, int] | None = None):
    from sweet_pipeline.keyframes.annotation_io import load_annotations

    return load_annotations(store.path(ANNOTATIONS, task) / ANNOTATIONS_FILE, lengths)[1]


def load_task_data(store: ArtifactStore, task: str):
    """(episodes, annotations, dataset meta) of one task."""
    return load_episodes(store, task), load_task_annotations(store, task), load_dataset_meta(store, task)


def load_task_triplets(store: ArtifactStore, task: str):
    from sweet_pipeline.keyframes.triplets import load_triplets

    return load_triplets(store.path(ARROWS, task))


def load_held_out(store: ArtifactStore, task: str, with_images: bool = False):
    """(HeldOutSet, task-state probe) of one task: what every held-out planner table is scored against.
    ``with_images`` also returns the episodes' frames (the planner asset plans from them)."""
    from sweet_pipeline.evaluation.keyframe_eval import HeldOutSet
    from sweet_pipeline.evaluation.probe import load_probe

    arrays, infos = load_task_triplets(store, task)
    meta = load_dataset_meta(store, task)
    episodes = load_episodes(store, task, with_images=with_images)
    held_out = HeldOutSet(arrays, infos, episodes, camera_matrix_of(meta), meta["image_size"])
    return held_out, load_probe(store.path(PROBE, task))


def held_out_plan_objects(store: ArtifactStore, task: str, probe, splits: tuple[str, ...] = ("heldout", "unseen")
                          ) -> dict[str, dict]:
    """``evaluation.cue_control.held_out_plan_presence`` of edited_targets' successive plans for each of
    ``splits`` that has episodes: does the moved object appear once (what cue_controllability stores and
    ``benchmarks.plan_objects`` prints)."""
    from sweet_pipeline.evaluation.cue_control import held_out_plan_presence

    episodes, annotations, meta = load_task_data(store, task)
    edits, index = load_edits(store, task)
    present = {e.meta["split"] for e in episodes}
    return {s: held_out_plan_presence(episodes, annotations, edits["plans"], plan_episode_order(index),
                                      camera_matrix_of(meta), meta["image_size"], probe, split=s)
            for s in splits if s in present}


def exemplar_bank(store: ArtifactStore):
    """The planner LoRA's exemplar bank: every task's training transitions, in task order, with their cue
    end points and end gripper states, then every task's counterfactual exemplars where that asset made any
    (what planner_lora stores; benchmarks rebuild it for banks saved without end points)."""
    from sweet_pipeline.keyframes.triplets import COUNTERFACTUAL_SPLIT, load_triplets
    from sweet_pipeline.planner.exemplars import ExemplarBank
    from sweet_pipeline.tasks import TASK_NAMES

    banks = [ExemplarBank.from_transitions(*load_task_triplets(store, t)) for t in TASK_NAMES]
    banks += [ExemplarBank.from_transitions(*load_triplets(store.path(COUNTERFACTUALS, t)), COUNTERFACTUAL_SPLIT)
              for t in TASK_NAMES if counterfactual_count(store, t)]
    return ExemplarBank.concatenate(banks)


def counterfactual_count(store: ArtifactStore, task: str) -> int:
    """How many counterfactual exemplars the task's ``counterfactual_exemplars`` artifact holds (0 when it made
    none, or has not been materialised: stores from before it)."""
    path = store.path(COUNTERFACTUALS, task) / COUNTERFACTUALS_FILE
    return int(json.loads(path.read_text())["exemplars"]) if path.exists() else 0


def displaced_frames(store: ArtifactStore, task: str) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """The task's counterfactual exemplars as task-state probe data: ((target frames, points (n, 2, 2),
    closed (n,)), held-back mask), the mask from ``evaluation.probe.displaced_check_mask``. An artifact
    written before the task state was recorded is an error naming it."""
    from sweet_pipeline.evaluation.probe import displaced_check_mask
    from sweet_pipeline.keyframes.triplets import TRIPLETS_FILE, load_triplets

    arrays, infos = load_triplets(store.path(COUNTERFACTUALS, task))
    missing = [k for k in ("target_points", "target_closed") if k not in arrays]
    if missing:
        raise ValueError(f"{store.path(COUNTERFACTUALS, task) / TRIPLETS_FILE}: no {', '.join(missing)} (written "
                         f"before counterfactual exemplars recorded their task state); re-materialise "
                         f"{COUNTERFACTUALS} for {task}")
    check = displaced_check_mask([i.episode_index for i in infos])
    return (arrays["target_frames"], arrays["target_points"], arrays["target_closed"]), check


def probe_floor(store: ArtifactStore, task: str, frames: str = "real") -> dict:
    """The task-state probe's own errors (gripper_px, object_px, gripper_state_agreement) on real held-out
    frames (``frames="real"``), on the displaced-arm frames held back from its training (``"displaced"``,
    with their count) or on finger-swapped pairs of held-out frames (``"finger_pairs"``: only the fingers tell
    open from closed there): the resolution of every task-state figure read through it; empty when it has none."""
    files = {"real": PROBE_FLOOR_FILE, "displaced": PROBE_DISPLACED_FLOOR_FILE,
             "finger_pairs": PROBE_FINGER_PAIRS_FLOOR_FILE}
    if frames not in files:
        raise ValueError(f"frames must be one of {', '.join(files)}, got {frames!r}")
    path = store.path(PROBE, task) / files[frames]
    return json.loads(path.read_text()) if path.exists() else {}


def probe_resolution(store: ArtifactStore, task: str) -> dict:
    """The probe's own errors as controllability rows: gripper px and open/closed agreement on real held-out
    frames (also on those whose fingers show the command, and of the context readout) and on held-back
    displaced-arm frames, open/closed on finger-swapped held-out pairs (None where it has none)."""
    real, displaced = probe_floor(store, task), probe_floor(store, task, "displaced")
    pairs = probe_floor(store, task, "finger_pairs")
    return {"probe_gripper_px_on_real_frames": real.get("gripper_px"),
            "probe_state_agreement_on_real_frames": real.get("gripper_state_agreement"),
            # None for probes trained before probe-8; settled = fingers show the command
            "probe_state_agreement_on_settled_real_frames": real.get("gripper_state_agreement_settled"),
            "probe_context_state_agreement_on_real_frames": real.get("context_state_agreement"),
            "probe_gripper_px_on_displaced_frames": displaced.get("gripper_px"),
            "probe_state_agreement_on_displaced_frames": displaced.get("gripper_state_agreement"),
            "probe_displaced_frames": displaced.get("frames"),
            "probe_state_agreement_on_finger_pairs": pairs.get("gripper_state_agreement")}


def planner_dirs(store: ArtifactStore) -> tuple[Path, Path]:
    """(planner_base, planner_lora) directories: what ``sweet_pipeline.backends.load_planner`` reads."""
    return store.path(BASE, None), store.path(LORA, None)


def load_training_summary(store: ArtifactStore, name: str, partition: str | None = None) -> dict:
    return json.loads((store.path(name, partition) / TRAINING_FILE).read_text())


def save_training_summary(directory: Path, summary: dict) -> None:
    (Path(directory) / TRAINING_FILE).write_text(json.dumps(summary))


def load_edits(store: ArtifactStore, task: str) -> tuple[dict[str, np.ndarray], dict]:
    """edited_targets of a task: (arrays, index with 'single_step' and 'plans' records)."""
    from safetensors.numpy import load_file

    path = store.path(EDITS, task)
    return load_file(str(path / EDITS_FILE)), json.loads((path / EDITS_INDEX_FILE).read_text())


def plan_episode_order(edits_index: dict) -> list[int]:
    """Episode index of each row of edited_targets' stacked plans."""
    return [p["episode_index"] for p in edits_index["plans"]]


def load_json(store: ArtifactStore, name: str, partition: str | None, filename: str):
    return json.loads((store.path(name, partition) / filename).read_text())


def load_training_set(store: ArtifactStore, task: str):
    """mixed_dataset of a task: (training episodes, their annotations, {(episode_index, step): (n, H, W, 3)
    kept edited goals}, chunk stride); the episodes carry their eye-in-hand frames where it rendered them."""
    from safetensors.numpy import load_file

    index = load_json(store, MIXED, task, MIXED_INDEX_FILE)
    goals = load_file(str(store.path(MIXED, task) / MIXED_GOALS_FILE))["edited_goals"]
    by_index = {a.episode_index: a for a in load_task_annotations(store, task)}
    wanted = set(index["episodes"])
    episodes = [e for e in load_episodes(store, task) if e.meta["episode_index"] in wanted]
    rows: dict[tuple[int, int], list[int]] = {}
    for g in index["edited_goals"]:
        rows.setdefault((g["episode_index"], g["step"]), []).append(g["row"])
    edited = {key: goals[r] for key, r in rows.items()}
    wrist_path = store.path(MIXED, task) / MIXED_WRIST_FILE
    if wrist_path.exists():
        wrist = load_file(str(wrist_path))
        for e in episodes:
            e.wrist_images = wrist[str(e.meta["episode_index"])]
    return episodes, [by_index[e.meta["episode_index"]] for e in episodes], edited, index["chunk_stride"]


def write_reuse(directory: Path, reuse: dict) -> None:
    """Record in ``directory`` what its results depended on (``reuse.json``)."""
    (Path(directory) / REUSE_FILE).write_text(json.dumps(reuse, indent=1, sort_keys=True))


def same_reuse(directory: Path, reuse: dict) -> bool:
    """Whether ``directory``'s results depended on exactly ``reuse`` (False when it has no readable record)."""
    try:
        return json.loads((Path(directory) / REUSE_FILE).read_text()) == json.loads(json.dumps(reuse, sort_keys=True))
    except (OSError, ValueError):
        return False
