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
                true_closed: np.ndarray | None, probe: TaskStateProbe | None, image_size: int,
                lpips: LpipsScorer | None = None, **labels) -> list[dict]:
    rows = []
    for method, pred in predictions.items():
        row = {**labels, "method": method, **keyframe_metrics(pred, targets, lpips)}
        if probe is None or true_points is None:
            row["task_state"] = "unavailable: recorded episodes have no simulated object and gripper truth"
        else:
            row.update(task_state_error(probe, pred, true_points, true_closed, image_size))
        rows.append(row)
    return rows


class HeldOutSet:
    """The held-out transitions of one task and one split (seen-scene ``heldout`` or ``unseen``), with
    everything a planner is scored against: source frames, true end keyframes, prompts, cues, the true
    task state at the end frame and the retrieval baseline (nearest training keyframe). One definition
    for the assets and the benchmarks."""

    def __init__(self, arrays: dict[str, np.ndarray], infos: list, episodes: list, camera_matrix: np.ndarray | None,
                 image_size: int, split: str = "heldout") -> None:
        from sweet_pipeline.evaluation.probe import transition_truth
        from sweet_pipeline.planner.base import ArrowCue

        self.split = split  # "heldout" (seen scenes) or "unseen" (a scene variant never trained on)
        self.indices = [k for k, i in enumerate(infos) if i.split == split]
        self.train_indices = [k for k, i in enumerate(infos) if i.split == "train"]
        self.train_infos = [infos[k] for k in self.train_indices]  # e.g. where each subtask's keyframes end
        held = self.indices
        self.infos = [infos[k] for k in held]
        self.image_size = image_size
        self.sources = arrays["source_frames"][held]
        self.targets = arrays["target_frames"][held]
        self.arrow_frames = arrays["arrow_frames"][held]
        self.prompts = [i.prompt for i in self.infos]
        self.cues = [ArrowCue.of_transition(i) for i in self.infos]
        if not held:
            self.true_points = self.true_closed = self.nearest = None
            return
        if camera_matrix is not None and all(e.simulated for e in episodes):
            truth = transition_truth(episodes, self.infos, camera_matrix, image_size)
            self.true_points, self.true_closed = truth["end_points"], truth["end_closed"]
        else:  # recorded episodes: no object truth; task-state metrics are reported unavailable
            self.true_points = self.true_closed = None
        train = self.train_indices
        self.nearest = nearest_training_keyframe(self.sources, [i.step for i in self.infos],
                                                 arrays["source_frames"][train], arrays["target_frames"][train],
                                                 [infos[k].step for k in train])

    def __len__(self) -> int:
        return len(self.indices)

    def baselines(self) -> dict[str, np.ndarray]:
        """The do-nothing and retrieval rows every planner table carries."""
        return {"identity": self.sources, "nearest training keyframe": self.nearest}

    def edits(self, planner, seed: int, with_cue: bool = True) -> np.ndarray:
        return planner.edit_batch(self.sources, self.prompts, self.cues if with_cue else [None] * len(self), seed=seed)

    def planner_predictions(self, planner, seed: int) -> dict[str, np.ndarray]:
        """The planner's rows: with the cue, language only, and (when it edits from retrieved keyframes)
        the same editor from pure noise, the paper's way."""
        rows = {f"{planner.name}+arrow": self.edits(planner, seed),
                f"{planner.name} (language only)": self.edits(planner, seed, with_cue=False)}
        if planner.retrieval_strength:
            rows[f"{planner.name}+arrow (from noise)"] = self.edits(planner.without_retrieval(), seed)
        return rows

    def score(self, predictions: dict[str, np.ndarray], probe: TaskStateProbe | None, lpips: LpipsScorer | None = None,
              **labels) -> list[dict]:
        return metric_rows(predictions, self.targets, self.true_points, self.true_closed, probe, self.image_size,
                           lpips, split=self.split, **labels)
