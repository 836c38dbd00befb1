"""Recordings dropped into a folder: what each entry is, a fingerprint to notice new or changed ones, and
reading one into episodes with the same readers as ``sweet import``.

An entry is one recording: a robomimic HDF5 file (``.hdf5`` / ``.h5``; its task comes from the file's
``env_args.env_name``), a LeRobotDataset directory (``meta/info.json``), an MCAP log (``.mcap``) or a
directory of MCAP logs (one episode each). Hidden names and names with ``|`` are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.errors import InputError, reading
from sweet_pipeline.tasks import TASK_NAMES, get_task_spec


def recording_kind(path: Path) -> str | None:
    """The reader a drop-folder entry needs, or None for an entry that is no recording."""
    path = Path(path)
    if path.is_file():
        if path.suffix in (".hdf5", ".h5"):
            return "robomimic"
        return "mcap" if path.suffix == ".mcap" else None
    if path.is_dir():
        if (path / "meta" / "info.json").exists():
            return "lerobot"
        return "mcap" if any(path.glob("*.mcap")) else None
    return None


def scan(folder: Path) -> dict[str, str]:
    """{entry name: fingerprint} of the recordings in ``folder`` (empty when it does not exist yet)."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    from sweet_pipeline.data.sources import fingerprint_files

    return {p.name: fingerprint_files(p)["fingerprint"] for p in sorted(folder.iterdir())
            if not p.name.startswith(".") and "|" not in p.name and recording_kind(p) is not None}


@dataclass
class Recording:
    name: str
    kind: str
    task: str  # the task spec it performs
    episodes: list[Episode]
    meta: dict


def read_recording(path: Path, image_size: int, options: dict | None = None) -> Recording:
    """Read one entry. ``options``: the source keys of its kind (``sweet_pipeline.data.sources``), plus
    ``task`` (required for LeRobot and MCAP recordings; a robomimic file names its own)."""
    from sweet_pipeline.data.sources import SourceSpec, read_source, source_keys

    path = Path(path)
    kind = recording_kind(path)
    if kind is None:
        raise InputError(path, "not a recording (a robomimic .hdf5, a LeRobotDataset directory or .mcap logs)")
    opts = {}  # a robomimic file carries everything it needs
    if kind == "robomimic":
        from sweet_pipeline.data.robomimic import read_env_args

        with reading(path, "robomimic HDF5 file"):
            env_name = read_env_args(path).get("env_name")
        task = next((t for t in TASK_NAMES if get_task_spec(t).env_name == env_name), None)
        if task is None:
            raise InputError(path, f"env_name {env_name!r} is none of the tasks' environments", field="env_args")
    else:
        task = (options or {}).get("task")
        if task not in TASK_NAMES:
            raise InputError(path, f"drop_import.task = {task!r}: name the task these {kind} recordings perform "
                             f"({', '.join(TASK_NAMES)}); robomimic files carry theirs", field="drop_import.task")
        opts = {k: v for k, v in (options or {}).items() if k in source_keys(kind)}
    spec = SourceSpec.from_config(f"drop:{path.name}", {"kind": kind, "path": str(path), "heldout": 0, **opts})
    read = read_source(spec, get_task_spec(task), image_size, 0, log=lambda _: None)
    return Recording(path.name, kind, task, read.episodes, read.meta)
