"""Image-editing planners. Backends (kontext-tiny, flux-kontext) are registered by name in
``sweet_pipeline.backends``; callers ask it for one and never name a backend class."""

from sweet_pipeline.planner.base import ArrowCue, Planner, PlanStep, edit, plan, plan_batch

__all__ = ["ArrowCue", "PlanStep", "Planner", "edit", "plan", "plan_batch"]
