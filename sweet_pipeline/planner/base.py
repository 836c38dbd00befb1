"""The planner interface shared by every backend: single edits and successive plans."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ArrowCue:
    """A cue to draw on the frame being edited (normalised image points)."""

    start_point: tuple[float, float]
    end_point: tuple[float, float]
    gripper_transition: str
    cue: str = "arrow"

    @classmethod
    def of_transition(cls, info) -> ArrowCue:
        """The annotated cue of a keyframe transition: anything with its start/end points, gripper
        transition and cue kind (an annotation's transition, a ``keyframes.triplets.TripletInfo``)."""
        return cls(info.start_point, info.end_point, info.gripper_transition, info.cue)


@dataclass(frozen=True)
class PlanStep:
    """One edit of a plan: the subtask prompt and, optionally, its cue."""

    prompt: str
    arrow: ArrowCue | None = None


class Planner(Protocol):
    name: str

    def edit_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                   seed: int = 0) -> np.ndarray:
        """(N, H, W, 3) uint8 frames -> (N, H, W, 3) uint8 edited keyframes."""
        ...


def cue_frames(images: np.ndarray, arrows: list[ArrowCue | None]) -> np.ndarray:
    """Each frame with its cue drawn (OpenCV), or unchanged where there is none: a model's condition."""
    from sweet_pipeline.keyframes.arrows import draw_cue

    return np.stack([img if a is None else draw_cue(img, a.start_point, a.end_point, a.gripper_transition, a.cue)
                     for img, a in zip(images, arrows)])


def edit(planner: Planner, image: np.ndarray, text: str, arrow: ArrowCue | None = None, seed: int = 0) -> np.ndarray:
    return planner.edit_batch(image[None], [text], [arrow], seed=seed)[0]


def plan(planner: Planner, o0: np.ndarray, steps: list[PlanStep], seed: int = 0) -> list[np.ndarray]:
    """Successive editing: k_0 = o0; k_m = edit(k_{m-1}, prompt_m, cue_m), each cue drawn on the
    previous *generated* keyframe. Returns [k_0, k_1, ..., k_M]."""
    return plan_batch(planner, o0[None], [steps], seed=seed)[0]


def plan_batch(planner: Planner, o0s: np.ndarray, steps: list[list[PlanStep]], seed: int = 0,
               **edit_options) -> list[list[np.ndarray]]:
    """Plans for several first frames at once: edit m of every plan runs as one batch.
    ``edit_options`` go to every ``edit_batch`` call (e.g. kontext-tiny's ``exclude_episodes``)."""
    horizon = len(steps[0])
    if any(len(s) != horizon for s in steps):
        raise ValueError("plans in one batch must have the same editing horizon")
    frames = [np.asarray(o0s)]
    for m in range(horizon):
        frames.append(planner.edit_batch(frames[-1], [s[m].prompt for s in steps], [s[m].arrow for s in steps],
                                         seed=seed + m, **edit_options))
    return [[frames[m][i] for m in range(horizon + 1)] for i in range(len(o0s))]
