"""Training samples for the editor and the video baseline: (condition frame, plain source, target, prompt) batches.

- ``FramePairSampler``: temporally related frame pairs from whole episodes (how editing models are
  pre-trained): a source frame and a later frame of the same subtask, with that subtask's prompt
  and the cue of the gripper's motion between them. Used for the base editor.
- ``TransitionSampler``: the annotated keyframe transitions (the planner LoRA's data); optionally with
  each transition's leave-one-episode-out retrieved keyframe, for retrieval-aware training.
- ``ClipSampler``: dense clips ending at a keyframe (the video baseline's data).
Both apply arrow dropout: with probability p the condition is the plain frame (text is kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.keyframes.annotate import (
    CIRCLE_THRESHOLD,
    EpisodeAnnotation,
    ends_closed,
    gripper_closed,
    gripper_image_points,
    gripper_transition,
)
from sweet_pipeline.keyframes.arrows import draw_cue, draw_transition
from sweet_pipeline.keyframes.triplets import COUNTERFACTUAL_SPLIT, TripletInfo
from sweet_pipeline.planner.exemplars import ExemplarBank


@dataclass
class EditBatch:
    condition: np.ndarray  # (B, H, W, 3) uint8: source with cue, or plain source (dropout)
    source: np.ndarray  # (B, H, W, 3) uint8: plain source frame
    target: np.ndarray  # (B, H, W, 3) uint8
    prompts: list[str]
    # retrieval-aware training (optional): a retrieved keyframe per sample and which samples start their
    # flow from it instead of from the target, as retrieval-initialised edits do at planning time
    init: np.ndarray | None = None  # (B, H, W, 3) uint8
    init_mask: np.ndarray | None = None  # (B,) bool
    init_t: np.ndarray | None = None  # (B,) float: flow time of the masked samples' start


class TransitionSampler:
    def __init__(self, arrays: dict[str, np.ndarray], infos: list[TripletInfo], arrow_dropout: float = 0.5,
                 split: str = "train", retrieval_fraction: float = 0.0, retrieval_strength: float = 0.3,
                 cue_retrieval_radius: float = 0.0,
                 counterfactuals: tuple[dict[str, np.ndarray], list[TripletInfo]] | None = None,
                 counterfactual_exemplars: bool = False) -> None:
        """Keyframe transitions of ``split``. With ``retrieval_fraction`` > 0 that fraction of samples starts its
        flow from the transition's retrieved keyframe (leave-one-episode-out), as retrieval-initialised edits
        do; with ``cue_retrieval_radius`` > 0 (normalised) the neighbour is retrieved cue-aware, by the
        transition's own cue end point, as a planner with that radius retrieves at planning time.

        ``counterfactuals`` (``sim.counterfactual.counterfactual_triplets``): samples whose target was rendered
        with the gripper sent elsewhere; drawn like the transitions (one pool), their neighbours retrieved
        from the same bank of real transitions by their own cue's end point, so the cue is the only source of
        where the target's gripper is; with ``counterfactual_exemplars`` the bank holds them too, as a planner
        whose exemplar bank has them retrieves."""
        keep = np.array([i.split == split for i in infos])
        if not keep.any():
            raise ValueError(f"no {split} transitions to train on")
        self.arrow, self.plain, self.target = (arrays[k][keep] for k in ("arrow_frames", "source_frames",
                                                                        "target_frames"))
        own = [i for i, k in zip(infos, keep) if k]
        cf_infos = []
        if counterfactuals is not None:
            cf_arrays, cf_infos = counterfactuals
            self.arrow, self.plain, self.target = (np.concatenate([a, cf_arrays[k]]) for a, k in zip(
                (self.arrow, self.plain, self.target), ("arrow_frames", "source_frames", "target_frames")))
        self.counterfactual = np.arange(len(own) + len(cf_infos)) >= len(own)
        own += list(cf_infos)
        self.prompts = [i.prompt for i in own]
        self.arrow_dropout = arrow_dropout
        self.retrieval_fraction, self.retrieval_strength = retrieval_fraction, retrieval_strength
        self.neighbours = None
        if retrieval_fraction:
            # what the planner's bank (the same split's transitions, and the counterfactual keyframes when
            # ``counterfactual_exemplars``) retrieves for each, its own episode left out
            bank = ExemplarBank.from_transitions(arrays, infos, split)
            if counterfactual_exemplars and counterfactuals is not None:
                bank = ExemplarBank.concatenate([bank, ExemplarBank.from_transitions(*counterfactuals,
                                                                                     COUNTERFACTUAL_SPLIT)])
            self.neighbours = bank.nearest(self.plain, self.prompts, exclude_episodes=[i.episode_index for i in own],
                                           cue_end_points=[tuple(i.end_point) for i in own],
                                           cue_radius=cue_retrieval_radius,
                                           cue_end_closed=[ends_closed(i.gripper_transition) for i in own])

    def __len__(self) -> int:
        return len(self.prompts)

    def sample(self, rng: np.random.Generator, batch_size: int) -> EditBatch:
        idx = rng.integers(0, len(self), batch_size)
        # a counterfactual target cannot be told from the frame and text: its cue is never dropped
        drop = (rng.random(batch_size) < self.arrow_dropout) & ~self.counterfactual[idx]
        condition = np.where(drop[:, None, None, None], self.plain[idx], self.arrow[idx])
        batch = EditBatch(condition, self.plain[idx], self.target[idx], [self.prompts[i] for i in idx])
        if self.neighbours is not None:
            # t ~ U(0, strength): the part of the flow a retrieval-initialised edit runs
            batch.init, batch.init_mask = self.neighbours[idx], rng.random(batch_size) < self.retrieval_fraction
            batch.init_t = rng.random(batch_size) * self.retrieval_strength
        return batch


class FramePairSampler:
    def __init__(self, episodes: list[Episode], annotations: list[EpisodeAnnotation], camera_matrix: np.ndarray,
                 arrow_dropout: float = 0.5, keyframe_bias: float = 0.5) -> None:
        by_index = {a.episode_index: a for a in annotations}
        self.episodes = [e for e in episodes if e.meta.get("split", "train") == "train"]
        if not self.episodes:
            raise ValueError("no training episodes for the frame-pair sampler")
        self.annotations = [by_index[e.meta["episode_index"]] for e in self.episodes]
        # the gripper's image track, where the camera is calibrated and the pose recorded; without it only the
        # annotated keyframe pairs carry a cue (the annotation's own points), other pairs train cue-free
        self.points = [gripper_image_points(e, camera_matrix, e.images.shape[1])
                       if camera_matrix is not None and e.eef_pos is not None else None for e in self.episodes]
        self.arrow_dropout = arrow_dropout
        self.keyframe_bias = keyframe_bias

    def sample(self, rng: np.random.Generator, batch_size: int) -> EditBatch:
        cond, src, tgt, prompts = [], [], [], []
        for _ in range(batch_size):
            e = int(rng.integers(len(self.episodes)))
            episode, ann = self.episodes[e], self.annotations[e]
            tr = ann.transitions[int(rng.integers(len(ann.transitions)))]
            a, b = self._frames(rng, tr)
            cond.append(self._condition(rng, e, a, b))
            src.append(episode.images[a])
            tgt.append(self._target(episode, a, b))
            prompts.append(tr.prompt)
        return EditBatch(np.stack(cond), np.stack(src), np.stack(tgt), prompts)

    def _frames(self, rng: np.random.Generator, tr) -> tuple[int, int]:
        """Source frame a and target frame b inside transition ``tr``."""
        a = int(rng.integers(tr.start_frame, tr.end_frame))
        b = tr.end_frame if rng.random() < self.keyframe_bias else int(rng.integers(a + 1, tr.end_frame + 1))
        return a, b

    def _target(self, episode: Episode, a: int, b: int) -> np.ndarray:
        return episode.images[b]

    def _condition(self, rng: np.random.Generator, e: int, a: int, b: int) -> np.ndarray:
        """Frame a with the cue of the gripper's motion a -> b drawn on it, or plain (arrow dropout)."""
        episode, pts = self.episodes[e], self.points[e]
        source = episode.images[a]
        if rng.random() < self.arrow_dropout:
            return source
        if pts is None:
            annotated = [t for t in self.annotations[e].transitions if (t.start_frame, t.end_frame) == (a, b)]
            return draw_transition(source, annotated[0]) if annotated else source
        cmd = episode.gripper_command
        moved = float(np.linalg.norm(pts[b] - pts[a]))
        return draw_cue(source, tuple(pts[a]), tuple(pts[b]),
                        gripper_transition(gripper_closed(cmd[a]), gripper_closed(cmd[b])),
                        "circle" if moved < CIRCLE_THRESHOLD else "arrow")


class ClipSampler(FramePairSampler):
    """Dense clips for the video baseline: from a start frame a (the transition's start keyframe, or a
    random frame inside it, as for the base editor's pairs) to the transition's end keyframe, the
    ``clip_frames - 1`` frames after a, evenly spaced, the last being the end keyframe. The batch's
    target is (B, clip_frames - 1, H, W, 3); the condition is frame a with its cue (or plain)."""

    def __init__(self, episodes: list[Episode], annotations: list[EpisodeAnnotation], camera_matrix: np.ndarray,
                 clip_frames: int, arrow_dropout: float = 0.5, keyframe_bias: float = 0.5) -> None:
        super().__init__(episodes, annotations, camera_matrix, arrow_dropout)
        if clip_frames < 2:
            raise ValueError(f"clip_frames must be >= 2 (condition + at least one generated frame), got {clip_frames}")
        self.clip_frames = clip_frames
        self.start_bias = keyframe_bias  # probability that a clip starts at the start keyframe

    def _frames(self, rng: np.random.Generator, tr) -> tuple[int, int]:
        a = tr.start_frame if rng.random() < self.start_bias else int(rng.integers(tr.start_frame, tr.end_frame))
        return a, tr.end_frame

    def _target(self, episode: Episode, a: int, b: int) -> np.ndarray:
        return episode.images[clip_indices(a, b, self.clip_frames)[1:]]


def clip_indices(a: int, b: int, clip_frames: int) -> np.ndarray:
    """Frame indices of a clip from a to b: ``clip_frames`` evenly spaced, first a, last b."""
    return np.linspace(a, b, clip_frames).round().astype(int)


class MixedSampler:
    """Draw each batch from several samplers (e.g. one per task) in turn, by step parity."""

    def __init__(self, samplers: list) -> None:
        self.samplers = samplers

    def sample(self, rng: np.random.Generator, batch_size: int) -> EditBatch:
        counts = [batch_size // len(self.samplers) + (i < batch_size % len(self.samplers))
                  for i in range(len(self.samplers))]
        parts = [s.sample(rng, n) for s, n in zip(self.samplers, counts) if n]
        batch = EditBatch(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("condition", "source", "target")),
                          [x for p in parts for x in p.prompts])
        if any(p.init is not None for p in parts):  # samplers without retrieval contribute unmasked targets
            batch.init = np.concatenate([p.target if p.init is None else p.init for p in parts])
            batch.init_mask = np.concatenate([np.zeros(len(p.prompts), bool) if p.init is None else p.init_mask
                                              for p in parts])
            batch.init_t = np.concatenate([np.zeros(len(p.prompts)) if p.init is None else p.init_t for p in parts])
        return batch
