"""Read a local LeRobotDataset directory (a DROID copy, a user's own recordings) into recorded episodes.

lerobot's own loader does the reading (``LeRobotDataset(repo_id, root=..., video_backend="pyav")``,
frames through lerobot's ``decode_video_frames``), and it never touches a hub: lerobot downloads
whatever is missing locally, so every file the dataset's metadata names is checked first, and any
attempt to download during loading is turned into an error naming what was missing.

Which columns hold the camera, proprioception, gripper and actions is configuration
(:class:`LeRobotKeys`), with presets for the two DROID namings in circulation:

- ``droid-lerobot``: lerobot's DROID port (``observation.images.exterior_1_left``,
  ``observation.state.cartesian_position`` = xyz + roll/pitch/yaw, ``observation.state.gripper_position``,
  ``action.*``), 15 fps;
- ``droid-openpi``: openpi's naming (``exterior_image_1_left``, ``wrist_image_left``, ``joint_position``,
  ``gripper_position``, ``actions``), 15 fps; no end-effector pose, so cues come from annotation files.

Frames are centre-cropped to a square and resized (OpenCV, area interpolation) to ``image_size``.
"""

from __future__ import annotations

import fnmatch
import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from sweet_pipeline.data.schema import Episode, EpisodeFormatError
from sweet_pipeline.errors import InputError, reading

SUPPORTED_VERSIONS = ("v3.0",)  # lerobot 0.4.4 reads v3.0 only; it refuses v2.1 with BackwardCompatibilityError


@dataclass(frozen=True)
class LeRobotKeys:
    """Which dataset columns are which. Patterns (``action.*``) match in the dataset's feature order."""

    image: str
    state: tuple[str, ...]  # concatenated into the episode's proprioception
    gripper: str  # gripper position, mapped linearly from [gripper_open, gripper_closed] to [-1, 1]
    action: tuple[str, ...]
    eef_pose: str | None = None  # position + orientation column, if the recording has one
    eef_pose_format: str = "xyz_rpy"  # or "xyz_quat" (xyzw)
    gripper_open: float = 0.0
    gripper_closed: float = 1.0
    wrist_image: str | None = None  # recorded in the metadata; the planner edits the exterior view
    scene: str | None = None  # a column holding a scene id per frame (constant per episode), if any
    fps: int | None = None  # expected fps; None: whatever the dataset says

    def __post_init__(self) -> None:
        if self.gripper_open == self.gripper_closed:
            raise ValueError(f"gripper_open and gripper_closed are both {self.gripper_open}: the gripper signal "
                             "is mapped between them")
        if self.eef_pose_format not in ("xyz_rpy", "xyz_quat"):
            raise ValueError(f"eef_pose_format {self.eef_pose_format!r}: choose xyz_rpy or xyz_quat")

    def with_overrides(self, **values) -> LeRobotKeys:
        return replace(self, **{k: v for k, v in values.items() if v is not None})


PRESETS: dict[str, LeRobotKeys] = {
    "droid-lerobot": LeRobotKeys(
        image="observation.images.exterior_1_left", wrist_image="observation.images.wrist_left",
        state=("observation.state.cartesian_position", "observation.state.gripper_position"),
        gripper="observation.state.gripper_position", action=("action.*",),
        eef_pose="observation.state.cartesian_position", eef_pose_format="xyz_rpy", fps=15),
    "droid-openpi": LeRobotKeys(
        image="exterior_image_1_left", wrist_image="wrist_image_left",
        state=("joint_position", "gripper_position"), gripper="gripper_position", action=("actions",), fps=15),
}


# configuration and CLI names (episode_sources keys, sweet import lerobot options) -> LeRobotKeys fields
OPTION_FIELDS = {"image_key": "image", "state_keys": "state", "gripper_key": "gripper", "action_keys": "action",
                 "eef_pose_key": "eef_pose", "eef_pose_format": "eef_pose_format", "gripper_open": "gripper_open",
                 "gripper_closed": "gripper_closed", "scene_key": "scene"}


def keys_from_options(preset: str, options: dict) -> LeRobotKeys:
    """A preset with options by their configuration names over it (None = the preset's); ValueError for an
    unknown preset, option or value."""
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r}: choose one of {', '.join(PRESETS)}")
    unknown = set(options) - set(OPTION_FIELDS)
    if unknown:
        raise ValueError(f"unknown LeRobot option(s) {sorted(unknown)}; known: {', '.join(OPTION_FIELDS)}")
    return PRESETS[preset].with_overrides(**{OPTION_FIELDS[k]: tuple(v) if isinstance(v, list) else v
                                             for k, v in options.items()})


@dataclass
class LeRobotSummary:
    """What a read found, for logs and metadata."""

    root: str
    codebase_version: str
    fps: int
    episodes: int
    frames: int
    keys: dict = field(default_factory=dict)


def _rpy_to_quat(rpy: np.ndarray) -> np.ndarray:
    """Extrinsic roll/pitch/yaw (DROID's convention, as scipy's ``from_euler('xyz')``) -> xyzw."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", rpy).as_quat()


def _read_info(root: Path) -> dict:
    info_path = root / "meta" / "info.json"
    if not root.is_dir():
        raise InputError(root, "no such directory (a LeRobotDataset directory: meta/info.json, data/, videos/)")
    if not info_path.exists():
        raise InputError(info_path, "missing: not a LeRobotDataset directory (lerobot would try to download it)")
    with reading(info_path, "LeRobotDataset info.json"):
        info = json.loads(info_path.read_text())
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        hint = (" convert it with lerobot's `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`"
                if version == "v2.1" else "")
        raise InputError(info_path, f"dataset version {version!r}; lerobot 0.4.4 reads {', '.join(SUPPORTED_VERSIONS)}"
                         f".{hint}", field="codebase_version")
    return info


def _expected_files(root: Path, info: dict) -> list[Path]:
    """Every file lerobot will open for this dataset, from its metadata (missing ones it would download)."""
    import pyarrow.parquet as pq

    files = [root / "meta" / "tasks.parquet"]
    episode_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not episode_files:
        raise InputError(root / "meta" / "episodes", "no episode metadata (chunk-*/file-*.parquet)")
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    for path in episode_files:
        with reading(path, "LeRobotDataset episode metadata"):
            table = pq.read_table(path).to_pydict()
        for i in range(len(table["episode_index"])):
            files.append(root / info["data_path"].format(chunk_index=table["data/chunk_index"][i],
                                                         file_index=table["data/file_index"][i]))
            for key in video_keys:
                files.append(root / info["video_path"].format(
                    video_key=key, chunk_index=table[f"videos/{key}/chunk_index"][i],
                    file_index=table[f"videos/{key}/file_index"][i]))
    return list(dict.fromkeys(files))


@contextmanager
def _no_hub(root: Path) -> Iterator[None]:
    """While loading: a download attempt by lerobot becomes an error (local files were incomplete)."""
    from lerobot.datasets import lerobot_dataset as lds

    def refuse(*_args, **_kwargs):
        raise InputError(root, "lerobot found local files incomplete and tried to download from the hub; this "
                         "pipeline reads local directories only (check meta/ and data/ against meta/info.json)")

    saved = lds.LeRobotDatasetMetadata.pull_from_repo, lds.LeRobotDataset.download, lds.get_safe_version
    lds.LeRobotDatasetMetadata.pull_from_repo = refuse
    lds.LeRobotDataset.download = refuse
    lds.get_safe_version = refuse
    try:
        yield
    finally:
        lds.LeRobotDatasetMetadata.pull_from_repo, lds.LeRobotDataset.download, lds.get_safe_version = saved


def _match(patterns: tuple[str, ...], features: list[str], root: Path, role: str) -> list[str]:
    names: list[str] = []
    for pattern in patterns:
        hits = [f for f in features if fnmatch.fnmatchcase(f, pattern)]
        if not hits:
            raise InputError(root / "meta" / "info.json", f"no feature matches {pattern!r} (the {role} key the "
                             f"configuration names); the dataset has: {', '.join(features)}", field=pattern)
        names += [h for h in hits if h not in names]
    return names


def square_resize(frame: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop (H, W, 3) uint8 to a square, then resize to ``size`` (area interpolation)."""
    import cv2

    h, w = frame.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    crop = frame[top:top + side, left:left + side]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA) if side != size else crop.copy()


def read_lerobot(root: Path, keys: LeRobotKeys, image_size: int, task: str = "recorded",
                 episodes: list[int] | None = None, progress: bool = True) -> tuple[LeRobotSummary, Iterator[Episode]]:
    """Open a local LeRobotDataset; return its summary and an iterator of recorded episodes.

    Everything checkable without decoding (version, files, keys, fps) is checked before this returns.
    """
    root = Path(root)
    info = _read_info(root)
    features = list(info.get("features", {}))
    missing = [p for p in _expected_files(root, info) if not p.exists()]
    if missing:
        raise InputError(missing[0], f"missing ({len(missing)} file(s) the metadata names are absent; lerobot would "
                         "try to download them)", field="video" if "videos" in missing[0].parts else "data")
    image_key = _match((keys.image,), features, root, "image")[0]
    if info["features"][image_key].get("dtype") not in ("video", "image"):
        raise InputError(root / "meta" / "info.json", f"{image_key!r} is a {info['features'][image_key]['dtype']} "
                         "feature, not an image or video", field=image_key)
    state_keys = _match(keys.state, features, root, "state")
    gripper_key = _match((keys.gripper,), features, root, "gripper")[0]
    action_keys = _match(keys.action, features, root, "action")
    pose_key = _match((keys.eef_pose,), features, root, "end-effector pose")[0] if keys.eef_pose else None
    scene_key = _match((keys.scene,), features, root, "scene")[0] if keys.scene else None
    if keys.fps is not None and int(info["fps"]) != keys.fps:
        raise InputError(root / "meta" / "info.json", f"fps {info['fps']}, the key preset expects {keys.fps}",
                         field="fps")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import decode_video_frames

    with _no_hub(root), reading(root, "LeRobotDataset"):
        dataset = LeRobotDataset(root.name, root=root, video_backend="pyav")
    numeric = [*state_keys, gripper_key, *action_keys, *([pose_key] if pose_key else []),
               *([scene_key] if scene_key else []), "task_index"]
    table = dataset.hf_dataset.with_format("arrow", columns=list(dict.fromkeys(numeric)))
    tasks = dataset.meta.tasks  # DataFrame indexed by task text, column task_index
    task_text = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}
    wanted = list(range(dataset.meta.total_episodes)) if episodes is None else episodes
    summary = LeRobotSummary(str(root), info["codebase_version"], int(info["fps"]), len(wanted),
                             sum(int(dataset.meta.episodes[e]["length"]) for e in wanted),
                             {"image": image_key, "state": state_keys, "gripper": gripper_key, "action": action_keys,
                              "eef_pose": pose_key, "scene": scene_key, "wrist_image": keys.wrist_image})

    def column(chunk, name: str, ep: int) -> np.ndarray:
        values = np.asarray(np.stack(chunk.column(name).to_numpy(zero_copy_only=False)), dtype=np.float64)
        values = values.reshape(len(values), -1)
        if not np.isfinite(values).all():
            raise EpisodeFormatError(str(root), ep, name, "contains NaN or inf")
        return values

    def frames_of(ep: int, start: int, stop: int) -> np.ndarray:
        if info["features"][image_key]["dtype"] == "video":
            meta = dataset.meta.episodes[ep]
            path = root / dataset.meta.get_video_file_path(ep, image_key)
            ts = [float(meta[f"videos/{image_key}/from_timestamp"]) + i / dataset.fps for i in range(stop - start)]
            with reading(path, "video", episode=ep, field=image_key):
                video = decode_video_frames(path, ts, dataset.tolerance_s, "pyav")
        else:
            with reading(root, "image column", episode=ep, field=image_key):
                import torch

                video = torch.stack(dataset.hf_dataset.select_columns([image_key])[start:stop][image_key])
        arr = (video.permute(0, 2, 3, 1).numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
        return np.stack([square_resize(f, image_size) for f in arr])

    def generate() -> Iterator[Episode]:
        from tqdm import tqdm

        for ep in tqdm(wanted, desc=f"reading {root.name}", disable=not progress):
            meta = dataset.meta.episodes[ep]
            start, stop = int(meta["dataset_from_index"]), int(meta["dataset_to_index"])
            chunk = table[start:stop]
            gripper = column(chunk, gripper_key, ep)[:, 0]
            span = keys.gripper_closed - keys.gripper_open
            signal = np.clip(2.0 * (gripper - keys.gripper_open) / span - 1.0, -1.0, 1.0)
            eef_pos = eef_quat = None
            if pose_key:
                pose = column(chunk, pose_key, ep)
                width = 6 if keys.eef_pose_format == "xyz_rpy" else 7
                if pose.shape[1] != width:
                    raise EpisodeFormatError(str(root), ep, pose_key, f"{pose.shape[1]} values per frame; "
                                             f"{keys.eef_pose_format} needs {width}")
                eef_pos = pose[:, :3]
                eef_quat = _rpy_to_quat(pose[:, 3:6]) if keys.eef_pose_format == "xyz_rpy" else pose[:, 3:7]
            extra = {"episode_index": ep, "task_text": task_text.get(int(chunk.column("task_index")[0].as_py()), ""),
                     "fps": int(info["fps"])}
            if scene_key:
                scene = chunk.column(scene_key)[0].as_py()
                extra["scene"] = str(scene[0] if isinstance(scene, list) and len(scene) == 1 else scene)
            episode = Episode(
                task=task, seed=-1, images=frames_of(ep, start, stop),
                actions=np.concatenate([column(chunk, k, ep) for k in action_keys], axis=1),
                proprio=np.concatenate([column(chunk, k, ep) for k in state_keys], axis=1),
                gripper_signal=signal, eef_pos=eef_pos, eef_quat=eef_quat,
                source=f"lerobot:{root.name}#{ep}", meta=extra,
            )
            episode.validate(str(root), ep)
            yield episode

    return summary, generate()
