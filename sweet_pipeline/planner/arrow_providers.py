"""Where cues come from at planning time: recorded annotations, a user's image points, or none."""

from __future__ import annotations

from sweet_pipeline.keyframes.annotate import CIRCLE_THRESHOLD, EpisodeAnnotation
from sweet_pipeline.planner.base import ArrowCue, PlanStep
from sweet_pipeline.tasks import TaskSpec

ARROW_PROVIDERS = ("annotations", "user", "none")


def from_annotation(annotation: EpisodeAnnotation, with_arrows: bool = True) -> list[PlanStep]:
    """The recorded episode's own cues (ground-truth gripper motion) and prompts."""
    return [PlanStep(t.prompt,
                     ArrowCue(t.start_point, t.end_point, t.gripper_transition, t.cue) if with_arrows else None)
            for t in annotation.transitions]


def language_only(spec: TaskSpec) -> list[PlanStep]:
    return [PlanStep(spec.subtask_prompt(m)) for m in range(1, spec.editing_horizon + 1)]


def from_user_points(spec: TaskSpec, points: list[tuple[float, float, float, float]]) -> list[PlanStep]:
    """User-specified cues: one (x1, y1, x2, y2) normalised segment per step (None-free), gripper
    classes from the task spec's expected transitions."""
    if len(points) != spec.editing_horizon:
        raise ValueError(f"task {spec.name} plans {spec.editing_horizon} keyframes; got {len(points)} arrows")
    steps = []
    for m, (x1, y1, x2, y2) in enumerate(points, start=1):
        moved = ((x2 - x1) ** 2 + (y2 - y1) ** 2) ** 0.5
        cue = "circle" if moved < CIRCLE_THRESHOLD else "arrow"
        steps.append(PlanStep(spec.subtask_prompt(m),
                              ArrowCue((x1, y1), (x2, y2), spec.keyframes[m - 1].gripper_transition, cue)))
    return steps
