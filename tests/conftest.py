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


# --- the whole tiny graph, built once per test session and copied per module ------------------------------

# the modules that read it, in the order they run: the one that builds it first, then (collected last, so
# another xdist worker runs other files while the build goes on) the modules that change their copy
PIPELINE_MODULES = ("test_planner_pipeline.py", "test_pipeline_gpu_backends.py", "test_pipeline_operations.py")


def pytest_collection_modifyitems(config, items):
    """The shared graph's readers go last, except the first: with `--dist loadfile` the other worker then
    spends the build's minutes on the remaining files instead of waiting on its lock."""
    def rank(item) -> int:
        name = item.path.name
        if name not in PIPELINE_MODULES:
            return 1
        return 0 if name == PIPELINE_MODULES[0] else 2

    items.sort(key=rank)  # stable: each file keeps its own order


@pytest.fixture(scope="session")
def tiny_pipeline_build(tmp_path_factory, worker_id):
    """Every task through the whole graph on the tiny profile, on an on-disk SQLite instance: built by the
    first xdist worker that asks (a file lock), read by the others. Tests read it through the module-scoped
    `pipeline` copy, so a module that changes settings or forces runs cannot change what another sees."""
    import shutil

    from dagster import DagsterInstance
    from filelock import FileLock

    from assets.definitions import build_definitions
    from assets.main import run_pipeline

    base = tmp_path_factory.getbasetemp()
    if worker_id != "master":
        base = base.parent  # the session's own directory, which every worker's basetemp lives in
    root = base / "tiny_pipeline"
    with FileLock(str(root) + ".lock"):
        if (root / "failed").exists():
            pytest.fail(f"the shared tiny pipeline failed to build in another worker: {(root / 'failed').read_text()}")
        if not (root / "built").exists():
            shutil.rmtree(root, ignore_errors=True)
            (root / "dagster").mkdir(parents=True)
            (root / "dagster" / "dagster.yaml").write_text("")
            instance = DagsterInstance.from_config(str(root / "dagster"))
            try:
                ok = run_pipeline(build_definitions("tiny", str(root / "home")), instance, ["lift", "can", "square"])
            except BaseException as error:
                (root / "failed").write_text(repr(error))
                raise
            finally:
                instance.dispose()
            if not ok:
                (root / "failed").write_text("a run of the main job failed")
                pytest.fail("the tiny pipeline's main job failed")
            (root / "built").write_text("")
    return root


@pytest.fixture(scope="module")
def pipeline(tiny_pipeline_build, tmp_path_factory):
    """This module's own copy of the whole tiny graph: (ArtifactStore, DagsterInstance)."""
    from tiny_pipeline import copy_tiny_pipeline

    store, instance = copy_tiny_pipeline(tiny_pipeline_build, tmp_path_factory.mktemp("pipeline"))
    yield store, instance
    instance.dispose()
