"""Held-out keyframe evaluation: metric rows per method, including the identity and
nearest-training-keyframe baselines."""

from __future__ import annotations

import numpy as np

from sweet_pipeline.evaluation.metrics import LpipsScorer, keyframe_metrics
from sweet_pipeline.evaluation.probe import TaskStateProbe, task_state_error


def nearest_training_keyframe(sources: np.ndarray, steps: list[int], train_sources: np.ndarray,
                              train_targets: np.ndarray, train_steps: list[int]) -> np.ndarray:
    """For each source frame, the training target keyframe (same subtask step) whose own source
    frame is nearest in pixel space: a retrieval baseline that knows the task but cannot edit."""
    out = []
    ts = train_sources.reshape(len(train_sources), -1).astype(np.float32)
    train_steps_arr = np.asarray(train_steps)
    for src, step in zip(sources, steps):
        cand = np.flatnonzero(train_steps_arr == step)
        d = ((ts[cand] - src.reshape(-1).astype(np.float32)) ** 2).sum(1)
        out.append(train_targets[cand[int(np.argmin(d))]])
    return np.stack(out)


def metric_rows(predictions: dict[str, np.ndarray], targets: np.ndarray, true_points: np.ndarray,
                true_closed: np.ndarray, probe: TaskStateProbe, image_size: int,
                lpips: LpipsScorer | None = None, **labels) -> list[dict]:
    rows = []
    for method, pred in predictions.items():
        row = {**labels, "method": method, **keyframe_metrics(pred, targets, lpips)}
        row.update(task_state_error(probe, pred, true_points, true_closed, image_size))
        rows.append(row)
    return rows
