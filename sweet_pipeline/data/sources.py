"""Where a task's episodes come from, chosen by name in the configuration (like the backends).

``episode_sources`` in a profile maps a task partition to a source; a task without an entry uses the
scripted experts. Every non-scripted source reads with the same library functions as ``sweet import``:

    [cpu.episode_sources.lift]
    kind = "robomimic"            # robomimic HDF5 (ph layout), replayed and rendered in robosuite
    path = "data/lift/ph/image.hdf5"
    heldout = 20                  # the last 20 demos are held out (never trained on)

    [cpu.episode_sources.can]
    kind = "dataset"              # a directory written by `sweet import lerobot|mcap|robomimic`
    path = "data/my_can_robot"
    unseen_scenes = ["kitchen-2"] # episodes of these scenes form the unseen-scene test split

    kind = "lerobot"  (path, preset, image_key, state_keys, gripper_key, action_keys, eef_pose_key, ...)
    kind = "mcap"     (path, image_topic, gripper_topic, state_topic, joint_topic, action_topic, tolerance_s, ...)
    camera_matrix = "calib.json"  # recorded sources: 3 x 4 world -> pixel at image_size (projected arrows)

Splits: episodes of ``unseen_scenes`` -> ``unseen``; of the rest, the last ``heldout`` (default: the
profile's ``heldout_per_task``) -> ``heldout``; the others -> ``train``. Only ``train`` is ever trained on.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sweet_pipeline.data import lerobot_source, mcap_source
from sweet_pipeline.data.schema import Episode
from sweet_pipeline.errors import InputError, reading
from sweet_pipeline.tasks import TaskSpec

SOURCE_KINDS = ("scripted", "robomimic", "lerobot", "mcap", "dataset", "recordings")
_COMMON = {"kind", "path", "heldout", "unseen_scenes", "camera_matrix", "scene"}
_OPTIONS = {
    "scripted": set(),
    "robomimic": {"max_demos"},
    "dataset": set(),
    "recordings": set(),  # every recording of this task the drop-folder sensor imported (no path)
    "lerobot": {"preset", *lerobot_source.OPTION_FIELDS},  # the readers' own option names
    "mcap": set(mcap_source.OPTION_FIELDS),
}


def source_keys(kind: str) -> set[str]:
    """The keys a ``kind`` source takes besides ``kind``, ``path`` and ``heldout``."""
    return (_OPTIONS[kind] | _COMMON) - {"kind", "path", "heldout"}


def fingerprint_files(path: str | Path) -> dict:
    """Count, bytes and a digest of the names, sizes and modification times of everything at ``path``:
    the digest changes when the file (or any file under the directory) does."""
    root = Path(path)
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    stats = [(str(p.relative_to(root.parent)), p.stat().st_size, p.stat().st_mtime_ns) for p in files]
    return {"files": len(files), "bytes": sum(size for _, size, _ in stats),
            "fingerprint": hashlib.sha1(json.dumps(stats).encode()).hexdigest()[:12]}


@dataclass(frozen=True)
class SourceSpec:
    """One task's episode source, validated from the configuration."""

    kind: str = "scripted"
    path: str | None = None
    heldout: int | None = None  # None: the profile's heldout_per_task
    unseen_scenes: tuple[str, ...] = ()
    camera_matrix: str | None = None
    scene: str | None = None  # a scene id for every episode without one
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_config(cls, task: str, raw: dict | None) -> SourceSpec:
        where = f"episode_sources.{task}"
        raw = dict(raw or {"kind": "scripted"})
        kind = raw.get("kind", "scripted")
        if kind not in SOURCE_KINDS:
            raise InputError(where, f"kind {kind!r}: choose one of {', '.join(SOURCE_KINDS)}", field="kind")
        unknown = set(raw) - _COMMON - _OPTIONS[kind]
        if unknown:
            raise InputError(where, f"unknown key(s) {sorted(unknown)} for a {kind} source; it takes "
                             f"{sorted((_COMMON | _OPTIONS[kind]) - {'kind'})}", field=sorted(unknown)[0])
        if kind not in ("scripted", "recordings") and not raw.get("path"):
            raise InputError(where, f"a {kind} source needs a path", field="path")
        heldout = raw.get("heldout")
        if heldout is not None and (not isinstance(heldout, int) or heldout < 0):
            raise InputError(where, f"heldout {heldout!r}: a whole number >= 0", field="heldout")
        return cls(kind=kind, path=raw.get("path"), heldout=heldout,
                   unseen_scenes=tuple(str(s) for s in raw.get("unseen_scenes", ())),
                   camera_matrix=raw.get("camera_matrix"), scene=raw.get("scene"),
                   options={k: v for k, v in raw.items() if k in _OPTIONS[kind]})

    def fingerprint(self) -> dict:
        """Size and modification time of what ``path`` names (a changed file shows in the metadata)."""
        return fingerprint_files(self.path) if self.path else {}


@dataclass
class SourceRead:
    """What a source gives the episodes asset: episodes (splits assigned) and facts for the metadata."""

    episodes: list[Episode]
    meta: dict


def read_camera_matrix(path: str | Path, field: str = "camera_matrix") -> list:
    """A finite (3, 4) world -> pixel matrix from a JSON file, as nested lists."""
    import numpy as np

    with reading(path, "camera matrix JSON"):
        matrix = np.asarray(json.loads(Path(path).read_text()), dtype=np.float64)
    if matrix.shape != (3, 4) or not np.isfinite(matrix).all():
        raise InputError(path, f"shape {matrix.shape}, expected a finite 3 x 4 projection matrix", field=field)
    return matrix.tolist()


def _robomimic(spec: SourceSpec, task: TaskSpec, image_size: int, log: Callable[[str], None]) -> SourceRead:
    from sweet_pipeline.data.robomimic import check_task, import_robomimic, list_demos
    from sweet_pipeline.sim.env import make_env

    path = Path(spec.path)
    if not path.is_file():
        raise InputError(path, "no such file (a robomimic HDF5 file)", field=f"episode_sources.{task.name}.path")
    with reading(path, "robomimic HDF5 file"):
        demos = list_demos(path)
        check_task(path, task)
    if spec.options.get("max_demos"):
        demos = demos[: int(spec.options["max_demos"])]
    sim = make_env(task, image_size)
    episodes = []
    with reading(path, "robomimic HDF5 file"):
        for i, episode in enumerate(import_robomimic(path, task, image_size, demos=demos, sim=sim)):
            episode.meta["demo"] = demos[i]
            episodes.append(episode)
            log(f"{task.name}: replayed {demos[i]} ({i + 1}/{len(demos)}, {len(episode)} steps)")
    meta = {"camera_matrix": sim.camera_matrix(image_size), "camera": "agentview", "demos": demos}
    sim.close()
    return SourceRead(episodes, meta)


def _dataset(spec: SourceSpec, task: TaskSpec, image_size: int, log: Callable[[str], None]) -> SourceRead:
    from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta

    path = Path(spec.path)
    with reading(path, "episode dataset (written by `sweet import`)"):
        meta = read_sweet_meta(path)
        episodes = read_episodes(path, task.name)
    if meta.get("task") not in (task.name, "recorded"):
        raise InputError(path, f"dataset of task {meta.get('task')!r} configured as the source of {task.name!r}",
                         field="meta/sweet.json task")
    size = int(meta.get("image_size", 0))
    if size != image_size:
        raise InputError(path, f"frames are {size} px, the profile's image_size is {image_size}: re-import with "
                         f"--image-size {image_size}", field="image_size")
    log(f"{task.name}: read {len(episodes)} episodes from {path}")
    return SourceRead(episodes, {k: meta[k] for k in ("camera_matrix", "camera", "source_kind", "source_fps")
                                 if k in meta})


def _lerobot(spec: SourceSpec, task: TaskSpec, image_size: int, log: Callable[[str], None]) -> SourceRead:
    from sweet_pipeline.data.lerobot_source import keys_from_options, read_lerobot

    opts = dict(spec.options)
    preset = opts.pop("preset", "droid-lerobot")
    try:
        keys = keys_from_options(preset, opts)
    except ValueError as exc:
        raise InputError(f"episode_sources.{task.name}", str(exc), field="preset / keys") from exc
    summary, episodes = read_lerobot(Path(spec.path), keys, image_size, task=task.name)
    episodes = list(episodes)
    log(f"{task.name}: read {len(episodes)} episodes ({summary.frames} frames) from {spec.path}")
    return SourceRead(episodes, {"camera": summary.keys["image"], "keys": summary.keys, "source_fps": summary.fps})


def _mcap(spec: SourceSpec, task: TaskSpec, image_size: int, log: Callable[[str], None]) -> SourceRead:
    from sweet_pipeline.data.mcap_source import read_mcap, topics_from_options

    try:
        topics = topics_from_options(spec.options)
    except ValueError as exc:
        raise InputError(f"episode_sources.{task.name}", str(exc), field="topics") from exc
    episodes, dropped = [], {}
    for episode, stats in read_mcap(Path(spec.path), topics, image_size, task=task.name):
        episodes.append(episode)
        for role, n in stats.dropped_no_state.items():
            dropped[role] = dropped.get(role, 0) + n
    log(f"{task.name}: read {len(episodes)} MCAP episodes from {spec.path}; frames dropped without state: {dropped}")
    fps = float(sorted(e.meta["fps"] for e in episodes)[len(episodes) // 2]) if episodes else None
    return SourceRead(episodes, {"camera": topics.image, "frames_dropped": dropped, "source_fps": fps})


READERS: dict[str, Callable[..., SourceRead]] = {"robomimic": _robomimic, "dataset": _dataset, "lerobot": _lerobot,
                                                 "mcap": _mcap}


def assign_splits(episodes: list[Episode], heldout: int, unseen_scenes: tuple[str, ...],
                  default_scene: str | None = None) -> dict[str, int]:
    """Set ``meta['split']`` (train / heldout / unseen) in place; returns the counts."""
    for episode in episodes:
        if default_scene is not None:
            episode.meta.setdefault("scene", default_scene)
    unseen = [e for e in episodes if str(e.meta.get("scene")) in unseen_scenes]
    seen = [e for e in episodes if str(e.meta.get("scene")) not in unseen_scenes]
    for e in unseen:
        e.meta["split"] = "unseen"
    for i, e in enumerate(seen):
        e.meta["split"] = "heldout" if i >= len(seen) - heldout else "train"
    counts = {s: sum(e.meta["split"] == s for e in episodes) for s in ("train", "heldout", "unseen")}
    if counts["train"] == 0:
        raise InputError("episode_sources", f"no training episodes left after holding out {heldout} and "
                         f"{counts['unseen']} unseen-scene episodes of {len(episodes)}", field="heldout")
    return counts


def read_source(spec: SourceSpec, task: TaskSpec, image_size: int, heldout_default: int,
                log: Callable[[str], None] = print, datasets: list[Path] | None = None) -> SourceRead:
    """Episodes of a non-scripted source with splits assigned and the facts the episodes asset records.
    ``datasets``: for the ``recordings`` kind, the imported recordings' dataset directories."""
    if spec.kind == "scripted":
        raise ValueError("scripted episodes are collected by sweet_pipeline.sim.collect")
    if spec.kind == "recordings":
        reads = [_dataset(SourceSpec(kind="dataset", path=str(d)), task, image_size, log) for d in datasets or []]
        if not reads:
            raise InputError("episode_sources", f"no imported recordings of task {task.name!r} yet (drop them into "
                             "drop_folder; the sensor imports them)", field=task.name)
        episodes = [e for r in reads for e in r.episodes]
        for i, e in enumerate(episodes):  # one index space across the recordings
            e.meta["episode_index"] = i
        read = SourceRead(episodes, {"recordings": [str(d) for d in datasets], "camera_matrix": _one_camera(reads),
                                     "source_fps": reads[0].meta.get("source_fps")})
    else:
        read = READERS[spec.kind](spec, task, image_size, log)
    if not read.episodes:
        raise InputError(spec.path, "the source holds no episodes", field=f"episode_sources.{task.name}")
    counts = assign_splits(read.episodes, heldout_default if spec.heldout is None else spec.heldout,
                           spec.unseen_scenes, spec.scene)
    if spec.camera_matrix is not None:
        read.meta["camera_matrix"] = read_camera_matrix(spec.camera_matrix)
    read.meta.update({"source_kind": spec.kind, "source_path": str(spec.path),
                      "source_files": spec.fingerprint() if spec.path else {"recordings": len(datasets or [])},
                      "split_counts": counts, "simulated": all(e.simulated for e in read.episodes)})
    return read


def _one_camera(reads: list[SourceRead]) -> list | None:
    """The recordings' shared calibration; None unless every recording has the same one."""
    cameras = [r.meta.get("camera_matrix") for r in reads]
    return cameras[0] if all(c == cameras[0] for c in cameras) else None


def in_split_order(read: SourceRead) -> list[Episode]:
    """Episodes as written: training first, then held-out, then unseen (the order the scripted source uses)."""
    order = {"train": 0, "heldout": 1, "unseen": 2}
    return sorted(read.episodes, key=lambda e: order[e.meta["split"]])
