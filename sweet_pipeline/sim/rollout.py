"""Record scripted-expert demonstrations: simulate without a camera, keep the successful ones,
then render only their frames from the recorded simulator states."""

from __future__ import annotations

import numpy as np

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.sim.env import WRIST_CAMERA, SimEnv, project_points
from sweet_pipeline.sim.experts import make_expert

WARMUP_STEPS = 10  # zero-action steps after reset, as in the authors' evaluation


def observation_arrays(sim: SimEnv, obs: dict) -> dict[str, np.ndarray]:
    pos_key, quat_key = sim.spec.object_obs
    return {
        "eef_pos": np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
        "eef_quat": np.asarray(obs["robot0_eef_quat"], dtype=np.float64),
        "gripper_qpos": np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
        "object_pos": np.asarray(obs[pos_key], dtype=np.float64),
        "object_quat": np.asarray(obs[quat_key], dtype=np.float64),
    }


def warm_up(sim: SimEnv, seed: int, initial_state: np.ndarray | None = None) -> dict:
    """Reset to ``seed``'s initial state (or, the authors' protocol for recorded demos, reset and then
    restore ``initial_state``, a demo's first flattened state), then the zero-action warm-up steps."""
    obs = sim.reset(seed)
    if initial_state is not None:
        sim.set_flat_state(initial_state)
        obs = sim.observation()
    for _ in range(WARMUP_STEPS):
        obs = sim.step(np.zeros(7))
    return obs


def run_expert(sim: SimEnv, seed: int, noise_std: float = 0.08, clean_labels: bool = False,
               **expert_options) -> tuple[Episode, bool]:
    """Run the task's scripted expert from the initial state of ``seed``; no rendering. ``expert_options``
    set the expert's fields (``sim.experts``). ``clean_labels`` (DART-style): the position noise is added
    to the executed action only and the expert's noise-free action is recorded.

    Returns the episode (``images`` empty, shape (T, 0, 0, 3)) and whether the env's own success
    check held at the end.
    """
    obs = warm_up(sim, seed)
    expert = make_expert(sim, seed, noise_std=0.0 if clean_labels else noise_std, **expert_options)
    execution_noise = np.random.default_rng(20_000 + seed) if clean_labels else None
    rows: dict[str, list] = {k: [] for k in ("eef_pos", "eef_quat", "gripper_qpos", "object_pos", "object_quat")}
    actions, phases, states = [], [], []
    for _ in range(sim.spec.max_expert_steps):
        for k, v in observation_arrays(sim, obs).items():
            rows[k].append(v)
        states.append(sim.flat_state())
        step = expert.act(obs)
        actions.append(step.action)
        phases.append(step.phase)
        executed = step.action
        if execution_noise is not None:
            executed = step.action.copy()
            executed[:3] = np.clip(executed[:3] + execution_noise.normal(0.0, noise_std, 3), -1, 1)
        obs = sim.step(executed)
        if expert.finished:
            break
    success = sim.success()
    episode = Episode(
        task=sim.spec.name,
        seed=seed,
        images=np.zeros((len(actions), 0, 0, 3), dtype=np.uint8),
        actions=np.asarray(actions, dtype=np.float64),
        phases=np.asarray(phases, dtype=np.int64),
        sim_states=np.asarray(states, dtype=np.float64),
        source="expert",
        **{k: np.asarray(v) for k, v in rows.items()},
    )
    return episode, success


def render_episode(sim: SimEnv, episode: Episode, size: int | None = None) -> Episode:
    """Fill ``episode.images`` by re-rendering its recorded states (the only frames we pay for)."""
    episode.images = sim.render_states(episode.sim_states, size)
    return episode


def render_wrist(sim: SimEnv, episode: Episode, size: int) -> Episode:
    """Fill ``episode.wrist_images`` with the eye-in-hand view of its recorded states, at ``size``."""
    episode.wrist_images = sim.render_states(episode.require("sim_states", "rendering the wrist camera"), size,
                                             WRIST_CAMERA)
    return episode


def render_wrist_views(task: str, episodes: list[Episode], size: int, log=None, progress: bool = True) -> list[Episode]:
    """``render_wrist`` for every episode of ``task`` in one env of its own, with a progress bar and, given
    ``log``, a count every tenth episode."""
    from tqdm import tqdm

    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    sim = make_env(get_task_spec(task), size)
    try:
        for n, episode in enumerate(tqdm(episodes, desc=f"wrist frames ({task})", disable=not progress), 1):
            render_wrist(sim, episode, size)
            if log and (n % 10 == 0 or n == len(episodes)):
                log(f"{task}: wrist frames of {n}/{len(episodes)} episodes rendered")
    finally:
        sim.close()
    return episodes


def scene_gripper_points(sim: SimEnv, obs: dict) -> list[tuple[float, float]]:
    """Normalised image points of the gripper now and at each keyframe, from the scene's poses (the
    task geometry of its scripted expert, which is not run): the user-specified cue mode in simulation."""
    expert = make_expert(sim, seed=0, noise_std=0.0)
    world = np.stack([np.asarray(obs["robot0_eef_pos"], dtype=np.float64), *expert.keyframe_waypoints(obs)])
    points = project_points(world, sim.camera_matrix(), sim.image_size) / sim.image_size
    return [(float(x), float(y)) for x, y in points]
