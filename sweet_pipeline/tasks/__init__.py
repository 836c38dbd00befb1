"""Declarative task specs (Lift, Can, Square), loaded from ``specs.toml``.

Everything a task contributes (simulator env name, subtask texts, editing horizon, step budgets,
phase names) is data here, so planners and predictors stay task-agnostic.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from importlib import resources

TASK_NAMES: tuple[str, ...] = ("lift", "can", "square")


@dataclass(frozen=True)
class KeyframeSpec:
    """One subtask transition k_{m-1} -> k_m: the phase whose last frame is k_m, and its text."""

    end_phase: str
    text: str
    gripper_transition: str  # the class a demonstration shows; annotations measure their own


@dataclass(frozen=True)
class TaskSpec:
    name: str
    env_name: str
    expert: str  # name of the scripted expert in sweet_pipeline.sim.experts.EXPERTS
    task_text: str
    object_name: str
    object_obs: tuple[str, ...]
    editing_horizon: int
    subgoal_step_budgets: tuple[int, ...]
    max_expert_steps: int
    phases: tuple[str, ...]
    keyframes: tuple[KeyframeSpec, ...]
    # budgets when the ground truth is the scripted expert (a seed's own run) rather than a recorded demo;
    # empty = subgoal_step_budgets, the authors' (see specs.toml for why Can differs)
    scripted_step_budgets: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if len(self.keyframes) != self.editing_horizon:
            raise ValueError(
                f"task {self.name!r}: editing_horizon={self.editing_horizon} but "
                f"{len(self.keyframes)} keyframes are listed"
            )
        if len(self.subgoal_step_budgets) != self.editing_horizon:
            raise ValueError(f"task {self.name!r}: one step budget per subgoal is required")
        if self.scripted_step_budgets and len(self.scripted_step_budgets) != self.editing_horizon:
            raise ValueError(f"task {self.name!r}: one scripted step budget per subgoal is required")
        for kf in self.keyframes:
            if kf.end_phase not in self.phases:
                raise ValueError(f"task {self.name!r}: keyframe phase {kf.end_phase!r} not in phases")

    def step_budgets(self, scripted: bool) -> tuple[int, ...]:
        """Steps per subgoal in closed loop: the authors' budgets for trials from recorded demos, the
        scripted budgets (where set) for trials whose ground truth is the scripted expert."""
        return (self.scripted_step_budgets or self.subgoal_step_budgets) if scripted else self.subgoal_step_budgets

    def phase_index(self, phase: str) -> int:
        return self.phases.index(phase)

    def subtask_prompt(self, step: int) -> str:
        """The release's prompt form: task sentence + "StepN:" + step text (step is 1-based)."""
        return f"{self.task_text} Step{step}: {self.keyframes[step - 1].text}"


@cache
def _load_all() -> dict[str, TaskSpec]:
    raw = tomllib.loads(resources.files(__package__).joinpath("specs.toml").read_text())
    specs = {}
    for name, body in raw.items():
        body = dict(body)
        keyframes = tuple(KeyframeSpec(**kf) for kf in body.pop("keyframes"))
        specs[name] = TaskSpec(
            name=name,
            keyframes=keyframes,
            object_obs=tuple(body.pop("object_obs")),
            subgoal_step_budgets=tuple(body.pop("subgoal_step_budgets")),
            scripted_step_budgets=tuple(body.pop("scripted_step_budgets", ())),
            phases=tuple(body.pop("phases")),
            **body,
        )
    return specs


def get_task_spec(name: str) -> TaskSpec:
    specs = _load_all()
    if name not in specs:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(specs))}")
    return specs[name]


def task_for_env_name(env_name: str) -> TaskSpec:
    for spec in _load_all().values():
        if spec.env_name == env_name:
            return spec
    raise KeyError(f"no task spec for robosuite env {env_name!r}")
