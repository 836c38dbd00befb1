"""Shared fixtures: one small lift env and two recorded expert episodes for the whole session
(simulation and rendering are the slow parts; tests reuse them)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from sweet_pipeline.sim.env import make_env  # noqa: E402
from sweet_pipeline.sim.rollout import render_episode, run_expert  # noqa: E402
from sweet_pipeline.tasks import get_task_spec  # noqa: E402

TEST_SIZE = 64


@pytest.fixture(scope="session")
def lift_sim():
    sim = make_env(get_task_spec("lift"), TEST_SIZE)
    yield sim
    sim.close()


@pytest.fixture(scope="session")
def lift_episodes(lift_sim):
    episodes = []
    for i, seed in enumerate((1000, 1001)):
        episode, ok = run_expert(lift_sim, seed)
        assert ok, f"lift expert failed on seed {seed}"
        render_episode(lift_sim, episode)
        episode.meta["episode_index"] = i
        episodes.append(episode)
    return episodes
