"""Where cues come from at planning time: recorded annotations, a user's image points, the scene's
poses in simulation (``from_scene``: the user-specified mode computed from object and target), or none."""

from __future__ import annotations

from sweet_pipeline.keyframes.annotate import CIRCLE_THRESHOLD, EpisodeAnnotation, gripper_transition
from sweet_pipeline.planner.base import ArrowCue, PlanStep
from sweet_pipeline.tasks import TaskSpec


def from_annotation(annotation: EpisodeAnnotation, with_arrows: bool = True) -> list[PlanStep]:
    """The recorded episode's own cues (ground-truth gripper motion) and prompts."""
    return [PlanStep(t.prompt, ArrowCue.of_transition(t) if with_arrows else None) for t in annotation.transitions]


def language_only(spec: TaskSpec) -> list[PlanStep]:
    return [PlanStep(spec.subtask_prompt(m)) for m in range(1, spec.editing_horizon + 1)]


def from_user_points(spec: TaskSpec, points: list[tuple[float, float, float, float] | None],
                     texts: list[str] | None = None, end_states: list[str | None] | None = None) -> list[PlanStep]:
    """User-specified cues: a normalised (x1, y1, x2, y2) segment per step, or None for a language-only
    step; steps beyond the lists use the spec's text and no cue. Gripper classes come from the task
    spec's expected transitions, except where ``end_states[m]`` ("open" / "closed", the cue's colour)
    names the gripper's state at the end of step m; a short segment becomes a circle."""
    texts, end_states = texts or [], end_states or []
    if len(points) > spec.editing_horizon or len(texts) > spec.editing_horizon or \
            len(end_states) > spec.editing_horizon:
        raise ValueError(f"task {spec.name} plans {spec.editing_horizon} keyframes; got {len(points)} arrows, "
                         f"{len(texts)} texts and {len(end_states)} gripper states")
    if any(s not in (None, "open", "closed") for s in end_states):
        raise ValueError(f"gripper states must be 'open' or 'closed', got {end_states}")
    steps = []
    for m in range(1, spec.editing_horizon + 1):
        prompt = f"{spec.task_text} Step{m}: {texts[m - 1]}" if m <= len(texts) else spec.subtask_prompt(m)
        segment = points[m - 1] if m <= len(points) else None
        cue = None
        if segment is not None:
            x1, y1, x2, y2 = segment
            moved = ((x2 - x1) ** 2 + (y2 - y1) ** 2) ** 0.5
            transition = spec.keyframes[m - 1].gripper_transition
            if m <= len(end_states) and end_states[m - 1] is not None:
                transition = gripper_transition(transition.startswith("closed"), end_states[m - 1] == "closed")
            cue = ArrowCue((x1, y1), (x2, y2), transition, "circle" if moved < CIRCLE_THRESHOLD else "arrow")
        steps.append(PlanStep(prompt, cue))
    return steps


def from_scene(spec: TaskSpec, gripper_points: list[tuple[float, float]]) -> list[PlanStep]:
    """Cues from the gripper's image position now and where it should be at each keyframe
    (normalised image points, M + 1 of them), e.g. projected from ``PhaseExpert.keyframe_waypoints``:
    step m's arrow runs from point m-1 to point m."""
    if len(gripper_points) != spec.editing_horizon + 1:
        raise ValueError(f"task {spec.name} plans {spec.editing_horizon} keyframes: need "
                         f"{spec.editing_horizon + 1} gripper points, got {len(gripper_points)}")
    segments = [(*gripper_points[m], *gripper_points[m + 1]) for m in range(spec.editing_horizon)]
    return from_user_points(spec, segments)
