"""Image-editing planners, registered by name; asset code never branches on the backend."""

from sweet_pipeline.planner.base import ArrowCue, Planner, PlanStep, edit, plan, plan_batch

PLANNER_BACKENDS = ("kontext-tiny", "flux-kontext")

__all__ = ["ArrowCue", "PLANNER_BACKENDS", "PlanStep", "Planner", "edit", "plan", "plan_batch"]
