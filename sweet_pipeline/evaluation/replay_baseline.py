"""Nearest-demonstration replay: the simplest closed-loop baseline a learned predictor must beat.

For a trial seed, pick the training demonstration whose object started nearest (xy, and the object's yaw
where the task's grasp depends on it), reset to the trial's initial state, and execute that demo's
recorded actions open loop, step for step. Success is the env's own check at any step, as in
:func:`sweet_pipeline.evaluation.closed_loop.run_trial`; no camera, no planner, no model. A predictor
whose Table 2 success is not above this has learned no more than to repeat the nearest trajectory.

The scripted demos' actions carry the expert's exploration noise (``expert_noise``); the replay keeps it,
as a replayed human demo would keep the operator's.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.sim.env import SimEnv
from sweet_pipeline.sim.experts import yaw_of
from sweet_pipeline.sim.rollout import warm_up

YAW_WEIGHT_M = 0.05  # metres of start-position distance that one radian of object yaw counts as
REPLAY_VARIANT = "nearest-demo replay"  # its rows' "variant" in Table 2 (where the predictors' name theirs)
REPLAY_MODE = "open-loop replay"  # and their "mode", which tells the report a row is this baseline


def start_key(object_pos: np.ndarray, object_quat: np.ndarray | None, with_yaw: bool) -> np.ndarray:
    """What "nearest" compares: the object's start xy (m) and, ``with_yaw``, its yaw as (cos, sin) scaled
    by ``YAW_WEIGHT_M`` (a ring's grasp point turns with it; a cube's and a can's barely matter)."""
    key = [float(object_pos[0]), float(object_pos[1])]
    if with_yaw and object_quat is not None:
        yaw = yaw_of(np.asarray(object_quat, dtype=np.float64))
        key += [YAW_WEIGHT_M * np.cos(yaw), YAW_WEIGHT_M * np.sin(yaw)]
    return np.asarray(key)


@dataclass
class ReplayResult:
    task: str
    seed: int
    demo_index: int  # the replayed demo's episode_index
    start_distance_m: float  # between the trial's and the demo's object start (xy)
    success: bool
    success_step: int | None
    steps: int  # the replayed demo's length
    seconds: float


class NearestDemoReplay:
    """Replays, from a trial's initial state, the actions of the training demo that started nearest."""

    def __init__(self, episodes: list[Episode], with_yaw: bool = False, source: str = "the given episodes") -> None:
        """``source`` names the dataset in errors (e.g. the raw_episodes partition it was read from)."""
        usable = [e for e in episodes if e.object_pos is not None and e.actions is not None and len(e)]
        if not usable:
            fields = {"object_pos": [e.object_pos for e in episodes], "actions": [e.actions for e in episodes]}
            missing = [name for name, values in fields.items() if any(v is None for v in values)]
            raise ValueError(f"nearest-demo replay: none of the {len(episodes)} training episodes of {source} has "
                             "object positions and actions to replay"
                             + (f" (fields missing: {', '.join(missing)})" if missing else ""))
        self.episodes = usable
        self.with_yaw = with_yaw
        self.keys = np.stack([start_key(e.object_pos[0], None if e.object_quat is None else e.object_quat[0],
                                        with_yaw) for e in usable])

    def nearest(self, object_pos: np.ndarray, object_quat: np.ndarray | None) -> tuple[int, float]:
        """Index into ``episodes`` of the nearest demo and the xy distance of its object's start (m)."""
        key = start_key(object_pos, object_quat, self.with_yaw)
        i = int(np.argmin(np.linalg.norm(self.keys - key, axis=1)))
        return i, float(np.linalg.norm(self.keys[i, :2] - key[:2]))

    def run(self, sim: SimEnv, seed: int, initial_state: np.ndarray | None = None) -> ReplayResult:
        t0 = time.perf_counter()
        obs = warm_up(sim, seed, initial_state)
        pos_key, quat_key = sim.spec.object_obs
        i, distance = self.nearest(np.asarray(obs[pos_key]), np.asarray(obs[quat_key]))
        demo = self.episodes[i]
        success_step = None
        for t, action in enumerate(demo.actions):
            sim.step(np.asarray(action, dtype=np.float64))
            if sim.success():
                success_step = t + 1
                break
        return ReplayResult(sim.spec.name, seed, int(demo.meta.get("episode_index", i)), distance,
                            success_step is not None, success_step, len(demo.actions), time.perf_counter() - t0)


def as_trial(result: ReplayResult) -> dict:
    """A replay in the closed loop's trial-record form, so Table 2's success table takes it as one more row."""
    return {**asdict(result), "variant": REPLAY_VARIANT, "target": "none", "mode": REPLAY_MODE,
            "cues": "none", "endpoint_mse": None}


def summarise(results: list[ReplayResult]) -> dict:
    """Success rate with its Wilson 95 % interval, and the mean start distance to the replayed demo."""
    from sweet_pipeline.evaluation.stats import wilson_interval

    n, k = len(results), sum(r.success for r in results)
    low, high = wilson_interval(k, n)
    return {"trials": n, "successes": k, "success_rate": k / n if n else float("nan"), "wilson95": [low, high],
            "mean_start_distance_cm": 100 * float(np.mean([r.start_distance_m for r in results])) if n else None,
            "results": [asdict(r) for r in results]}
