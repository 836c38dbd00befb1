"""Import robomimic HDF5 demonstrations: replay the simulator states in robosuite, render the frames,
derive phases, and produce the same :class:`Episode` records as the scripted experts.

Layout read (robomimic's): ``data`` group with the ``env_args`` attribute (JSON: ``env_name``,
``env_kwargs``); ``data/demo_N/states`` (T, S) and ``data/demo_N/actions`` (T, 7); optional
``model_file`` attribute (MJCF the demo was recorded in, used when present) and ``obs/`` group
(not needed: observations are recomputed from the states).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sweet_pipeline.data.schema import ACTION_DIM, Episode, EpisodeFormatError
from sweet_pipeline.keyframes.phases import derive_phases
from sweet_pipeline.sim.env import SimEnv, disable_msaa, make_env
from sweet_pipeline.sim.rollout import observation_arrays
from sweet_pipeline.tasks import TaskSpec


def _demo_number(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else 1 << 30


def read_env_args(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise EpisodeFormatError(str(path), "-", "data", "missing group (not a robomimic file)")
        if "env_args" not in f["data"].attrs:
            raise EpisodeFormatError(str(path), "-", "data.attrs['env_args']", "missing attribute")
        try:
            return json.loads(f["data"].attrs["env_args"])
        except (TypeError, json.JSONDecodeError) as exc:
            raise EpisodeFormatError(str(path), "-", "data.attrs['env_args']", f"not JSON: {exc}") from exc


def list_demos(path: Path) -> list[str]:
    import h5py

    with h5py.File(path, "r") as f:
        names = sorted(f["data"].keys(), key=_demo_number)
    demos = [n for n in names if n.startswith("demo_")]
    if not demos:
        raise EpisodeFormatError(str(path), "-", "data/demo_N", "no demo groups")
    return demos


def check_task(path: Path, spec: TaskSpec) -> None:
    env_name = read_env_args(path).get("env_name")
    if env_name != spec.env_name:
        raise EpisodeFormatError(str(path), "-", "data.attrs['env_args'].env_name",
                                 f"{env_name!r} does not match task {spec.name!r} ({spec.env_name})")


def replay_demo(sim: SimEnv, path: Path, demo: str, image_size: int) -> Episode:
    """Re-render one demo from its states; raises EpisodeFormatError naming file, demo and key."""
    import h5py

    source = str(path)
    with h5py.File(path, "r") as f:
        group = f["data"].get(demo)
        if group is None:
            raise EpisodeFormatError(source, demo, f"data/{demo}", "missing group")
        for key in ("states", "actions"):
            if key not in group:
                raise EpisodeFormatError(source, demo, f"data/{demo}/{key}", "missing dataset")
        states = np.asarray(group["states"], dtype=np.float64)
        actions = np.asarray(group["actions"], dtype=np.float64)
        model_xml = group.attrs.get("model_file")
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
        raise EpisodeFormatError(source, demo, f"data/{demo}/actions",
                                 f"shape {actions.shape}, expected (T, {ACTION_DIM})")
    expected_state = sim.flat_state().shape[0]
    if states.ndim != 2 or states.shape[0] != actions.shape[0]:
        raise EpisodeFormatError(source, demo, f"data/{demo}/states",
                                 f"shape {states.shape}, expected ({actions.shape[0]}, S): one state per action")
    if model_xml is not None:
        model_xml = model_xml.decode() if isinstance(model_xml, bytes) else str(model_xml)
        try:
            sim.env.reset_from_xml_string(sim.env.edit_model_xml(model_xml))
        except Exception as exc:  # ElementTree's ParseError, MuJoCo's ValueError on a model it cannot compile
            raise EpisodeFormatError(source, demo, f"data/{demo}.attrs['model_file']",
                                     f"not a MuJoCo model robosuite can load ({type(exc).__name__}: {exc})") from exc
        disable_msaa(sim.env)
        expected_state = sim.flat_state().shape[0]
    if states.shape[1] != expected_state:
        raise EpisodeFormatError(source, demo, f"data/{demo}/states",
                                 f"state size {states.shape[1]}, this robosuite model has {expected_state}")
    rows: dict[str, list] = {}
    frames = []
    for state in states:
        sim.set_flat_state(state)
        for k, v in observation_arrays(sim, sim.observation()).items():
            rows.setdefault(k, []).append(v)
        frames.append(sim.render(image_size))
    episode = Episode(
        task=sim.spec.name, seed=-1, images=np.stack(frames), actions=actions, sim_states=states,
        phases=np.zeros(len(actions), dtype=np.int64), source=f"robomimic:{path.name}#{demo}",
        **{k: np.asarray(v) for k, v in rows.items()},
    )
    episode.phases = derive_phases(sim.spec, episode, source, demo)
    episode.validate(source, demo)
    return episode


def import_robomimic(path: Path, spec: TaskSpec, image_size: int, demos: list[str] | None = None,
                     sim: SimEnv | None = None) -> Iterator[Episode]:
    """Yield one replayed, rendered, phase-labelled episode per demo of a robomimic file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    check_task(path, spec)
    sim = sim or make_env(spec, image_size)
    for demo in demos or list_demos(path):
        yield replay_demo(sim, path, demo, image_size)
