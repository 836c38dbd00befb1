"""Keyframe annotations: one keyframe at each task-critical moment, with text and a spatial cue.

A transition k_{m-1} -> k_m carries its frame indices, the subtask text, the gripper transition
class and the cue: the gripper's image position at both keyframes (an arrow), or a circle when the
gripper barely moves in the image. Points are stored normalised to [0, 1] (x right, y down) so
one annotation serves every rendering size.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from sweet_pipeline.data.schema import Episode, EpisodeFormatError
from sweet_pipeline.sim.env import project_points
from sweet_pipeline.tasks import TaskSpec

GRIPPER_TRANSITIONS = ("open->closed", "closed->closed", "closed->open", "open->open")
CIRCLE_THRESHOLD = 0.035  # image displacement (fraction of the image side) below which the cue is a circle


def gripper_closed(command: float) -> bool:
    return bool(command > 0.0)


def gripper_transition(closed_start: bool, closed_end: bool) -> str:
    return f"{'closed' if closed_start else 'open'}->{'closed' if closed_end else 'open'}"


def ends_closed(transition: str) -> bool:
    """Whether a gripper transition (a cue's colour, e.g. "open->closed") ends with the gripper closed."""
    return transition.split("->")[1] == "closed"


@dataclass
class Transition:
    step: int  # 1-based subtask number m (k_{m-1} -> k_m)
    start_frame: int
    end_frame: int
    text: str  # the step text, e.g. "Move down to grasp the red cube."
    prompt: str  # task sentence + "StepN:" + step text, the planner's subtask text
    gripper_transition: str
    cue: str  # "arrow" or "circle"
    start_point: tuple[float, float]  # normalised (x, y) of the gripper at start_frame
    end_point: tuple[float, float]

    @classmethod
    def from_json(cls, d: dict) -> Transition:
        """The inverse of ``asdict``: JSON's [x, y] lists back to tuples."""
        return cls(**{**d, "start_point": tuple(d["start_point"]), "end_point": tuple(d["end_point"])})


@dataclass
class EpisodeAnnotation:
    task: str
    episode_index: int
    seed: int
    num_frames: int
    transitions: list[Transition] = field(default_factory=list)
    source: str = "phases"

    @property
    def keyframe_indices(self) -> list[int]:
        return [self.transitions[0].start_frame] + [t.end_frame for t in self.transitions]

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> EpisodeAnnotation:
        """The inverse of :meth:`to_json` (no validation: for the project's own artifacts; user files go through
        ``annotation_io.load_annotations``)."""
        return cls(**{**d, "transitions": [Transition.from_json(t) for t in d["transitions"]]})


def keyframes_from_phases(spec: TaskSpec, phases: np.ndarray, source: str, episode: int) -> list[int]:
    """k_0 = frame 0; k_m = the last frame of the keyframe's phase (after k_{m-1})."""
    indices = [0]
    for kf in spec.keyframes:
        phase = spec.phase_index(kf.end_phase)
        hits = np.flatnonzero(phases == phase)
        hits = hits[hits > indices[-1]]
        if hits.size == 0:
            raise EpisodeFormatError(source, episode, "phase",
                                     f"no frame in phase {kf.end_phase!r} after frame {indices[-1]}")
        indices.append(int(hits[-1]))
    return indices


def gripper_image_points(episode: Episode, camera_matrix: np.ndarray, image_size: int) -> np.ndarray:
    """(T, 2) normalised image positions of the eef (between the fingertips) for every frame."""
    return project_points(episode.eef_pos, camera_matrix, image_size) / float(image_size)


def build_transitions(
    spec: TaskSpec,
    episode: Episode,
    keyframes: list[int],
    points: np.ndarray,
    texts: list[str] | None = None,
    circle_threshold: float = CIRCLE_THRESHOLD,
) -> list[Transition]:
    transitions = []
    command = episode.gripper_command
    for m in range(1, len(keyframes)):
        a, b = keyframes[m - 1], keyframes[m]
        p0, p1 = points[a], points[b]
        moved = float(np.linalg.norm(p1 - p0))
        text = texts[m - 1] if texts else spec.keyframes[m - 1].text
        transitions.append(
            Transition(
                step=m,
                start_frame=a,
                end_frame=b,
                text=text,
                prompt=f"{spec.task_text} Step{m}: {text}",
                gripper_transition=gripper_transition(gripper_closed(command[a]), gripper_closed(command[b])),
                cue="circle" if moved < circle_threshold else "arrow",
                start_point=(float(p0[0]), float(p0[1])),
                end_point=(float(p1[0]), float(p1[1])),
            )
        )
    return transitions


def annotate_from_phases(
    spec: TaskSpec,
    episode: Episode,
    episode_index: int,
    camera_matrix: np.ndarray,
    image_size: int,
    circle_threshold: float = CIRCLE_THRESHOLD,
) -> EpisodeAnnotation:
    """Annotation from the privileged phase labels (scripted or phase-derived episodes)."""
    keyframes = keyframes_from_phases(spec, episode.require("phases", "phase-derived keyframes"), episode.source,
                                      episode_index)
    points = gripper_image_points(episode, camera_matrix, image_size)
    return EpisodeAnnotation(
        task=spec.name,
        episode_index=episode_index,
        seed=episode.seed,
        num_frames=len(episode),
        transitions=build_transitions(spec, episode, keyframes, points, circle_threshold=circle_threshold),
        source="phases",
    )
