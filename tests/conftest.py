"""Shared fixtures: one small lift env and two recorded expert episodes for the whole session
(simulation and rendering are the slow parts; tests reuse them)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from sweet_pipeline.sim.env import make_env  # noqa: E402
from sweet_pipeline.sim.rollout import render_episode, run_expert  # noqa: E402
from sweet_pipeline.tasks import get_task_spec  # noqa: E402

TEST_SIZE = 64


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Before each test's fixtures: forget Dagster's current defs-state storage. Dagster 1.13.27 keeps it
    in a context variable that every entered instance sets and resets on exit. In the full suite, one
    reset ran out of order and left it pointing at a disposed test instance. After that, every Definitions
    resolved outside an instance context failed ("Attempted to resolve undefined DagsterInstance
    weakref"), 23 tests in all. Each module's tests pass alone. One process per deployment never
    meets this; a test process builds hundreds of instances."""
    from dagster._core.storage.defs_state.base import _current_storage

    _current_storage.set(None)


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
