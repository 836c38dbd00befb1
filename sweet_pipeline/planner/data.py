"""Training samples for the editor: (condition frame, plain source, target, prompt) batches.

- ``FramePairSampler``: temporally related frame pairs from whole episodes (how editing models are
  pre-trained): a source frame and a later frame of the same subtask, with that subtask's prompt
  and the cue of the gripper's motion between them. Used for the base editor.
- ``TransitionSampler``: the annotated keyframe transitions (the planner LoRA's data).
Both apply arrow dropout: with probability p the condition is the plain frame (text is kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.keyframes.annotate import (
    CIRCLE_THRESHOLD,
    EpisodeAnnotation,
    gripper_closed,
    gripper_image_points,
    gripper_transition,
)
from sweet_pipeline.keyframes.arrows import draw_cue
from sweet_pipeline.keyframes.triplets import TripletInfo


@dataclass
class EditBatch:
    condition: np.ndarray  # (B, H, W, 3) uint8: source with cue, or plain source (dropout)
    source: np.ndarray  # (B, H, W, 3) uint8: plain source frame
    target: np.ndarray  # (B, H, W, 3) uint8
    prompts: list[str]


class TransitionSampler:
    def __init__(self, arrays: dict[str, np.ndarray], infos: list[TripletInfo], arrow_dropout: float = 0.5,
                 split: str = "train") -> None:
        keep = np.array([i.split == split for i in infos])
        if not keep.any():
            raise ValueError(f"no {split} transitions to train on")
        self.arrow, self.plain, self.target = (arrays[k][keep] for k in ("arrow_frames", "source_frames",
                                                                        "target_frames"))
        self.prompts = [i.prompt for i, k in zip(infos, keep) if k]
        self.arrow_dropout = arrow_dropout

    def __len__(self) -> int:
        return len(self.prompts)

    def sample(self, rng: np.random.Generator, batch_size: int) -> EditBatch:
        idx = rng.integers(0, len(self), batch_size)
        drop = rng.random(batch_size) < self.arrow_dropout
        condition = np.where(drop[:, None, None, None], self.plain[idx], self.arrow[idx])
        return EditBatch(condition, self.plain[idx], self.target[idx], [self.prompts[i] for i in idx])


class FramePairSampler:
    def __init__(self, episodes: list[Episode], annotations: list[EpisodeAnnotation], camera_matrix: np.ndarray,
                 arrow_dropout: float = 0.5, keyframe_bias: float = 0.5) -> None:
        by_index = {a.episode_index: a for a in annotations}
        self.episodes = [e for e in episodes if e.meta.get("split", "train") == "train"]
        if not self.episodes:
            raise ValueError("no training episodes for the frame-pair sampler")
        self.annotations = [by_index[e.meta["episode_index"]] for e in self.episodes]
        self.points = [gripper_image_points(e, camera_matrix, e.images.shape[1]) for e in self.episodes]
        self.arrow_dropout = arrow_dropout
        self.keyframe_bias = keyframe_bias

    def sample(self, rng: np.random.Generator, batch_size: int) -> EditBatch:
        cond, src, tgt, prompts = [], [], [], []
        for _ in range(batch_size):
            e = int(rng.integers(len(self.episodes)))
            episode, ann, pts = self.episodes[e], self.annotations[e], self.points[e]
            tr = ann.transitions[int(rng.integers(len(ann.transitions)))]
            a = int(rng.integers(tr.start_frame, tr.end_frame))
            b = tr.end_frame if rng.random() < self.keyframe_bias else int(rng.integers(a + 1, tr.end_frame + 1))
            source = episode.images[a]
            if rng.random() < self.arrow_dropout:
                condition = source
            else:
                cmd = episode.gripper_command
                moved = float(np.linalg.norm(pts[b] - pts[a]))
                condition = draw_cue(source, tuple(pts[a]), tuple(pts[b]),
                                     gripper_transition(gripper_closed(cmd[a]), gripper_closed(cmd[b])),
                                     "circle" if moved < CIRCLE_THRESHOLD else "arrow")
            cond.append(condition)
            src.append(source)
            tgt.append(episode.images[b])
            prompts.append(tr.prompt)
        return EditBatch(np.stack(cond), np.stack(src), np.stack(tgt), prompts)


class MixedSampler:
    """Draw each batch from several samplers (e.g. one per task) in turn, by step parity."""

    def __init__(self, samplers: list) -> None:
        self.samplers = samplers

    def sample(self, rng: np.random.Generator, batch_size: int) -> EditBatch:
        parts = [s.sample(rng, batch_size // len(self.samplers) + (i < batch_size % len(self.samplers)))
                 for i, s in enumerate(self.samplers)]
        parts = [p for p in parts if len(p.prompts)]
        return EditBatch(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("condition", "source", "target")),
                         [x for p in parts for x in p.prompts])
