"""Episodes <-> LeRobotDataset (lerobot 0.4.4's own writer, v3 layout).

Frames are stored as lossless PNG image features rather than video: keyframe metrics compare
generated images with these frames, and video compression would put codec artefacts into the
ground truth. ``LeRobotDataset(repo_id, root=path)`` loads the result offline.

Extra per-dataset facts (task name, camera matrix, image size, success rates) go in
``meta/sweet.json`` beside lerobot's own metadata.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sweet_pipeline.data.schema import ACTION_DIM, STATE_NAMES, Episode, EpisodeFormatError

IMAGE_KEY = "observation.images.agentview"
FPS = 20  # robosuite control frequency used here
SWEET_META = "meta/sweet.json"


def episode_features(image_size: int, sim_state_dim: int) -> dict:
    return {
        IMAGE_KEY: {"dtype": "image", "shape": (image_size, image_size, 3),
                    "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,),
                   "names": ["dx", "dy", "dz", "dax", "day", "daz", "gripper"]},
        "observation.gripper_command": {"dtype": "float32", "shape": (1,), "names": ["gripper_command"]},
        "observation.object_pose": {"dtype": "float32", "shape": (7,),
                                    "names": ["x", "y", "z", "qx", "qy", "qz", "qw"]},
        # float64: restoring a state must reproduce the rendered frame exactly
        "observation.sim_state": {"dtype": "float64", "shape": (sim_state_dim,), "names": None},
        "observation.eef_pos_f64": {"dtype": "float64", "shape": (3,), "names": ["x", "y", "z"]},
        "phase": {"dtype": "int64", "shape": (1,), "names": ["phase_index"]},
        "seed": {"dtype": "int64", "shape": (1,), "names": ["reset_seed"]},
    }


def write_episodes(
    episodes: Iterable[Episode],
    root: Path,
    repo_id: str,
    task_text: str,
    extra_meta: dict | None = None,
    progress: bool = True,
) -> int:
    """Write episodes (with images) as a new LeRobotDataset at ``root`` (which must not exist).

    Returns the number of episodes written.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = None
    count = 0
    meta: dict = dict(extra_meta or {})
    for episode in tqdm(episodes, desc=f"writing {repo_id}", disable=not progress):
        episode.validate(str(root), count)
        if dataset is None:
            size, state_dim = episode.images.shape[1], episode.sim_states.shape[1]
            dataset = LeRobotDataset.create(
                repo_id=repo_id, fps=FPS, features=episode_features(size, state_dim), root=root,
                robot_type="panda", use_videos=False,
            )
            meta.setdefault("image_size", int(size))
        for t in range(len(episode)):
            dataset.add_frame(
                {
                    IMAGE_KEY: episode.images[t],
                    "observation.state": episode.state[t].astype(np.float32),
                    "action": episode.actions[t].astype(np.float32),
                    "observation.gripper_command": np.array([episode.gripper_command[t]], dtype=np.float32),
                    "observation.object_pose": np.concatenate(
                        [episode.object_pos[t], episode.object_quat[t]]).astype(np.float32),
                    "observation.sim_state": episode.sim_states[t].astype(np.float64),
                    "observation.eef_pos_f64": episode.eef_pos[t].astype(np.float64),
                    "phase": np.array([episode.phases[t]], dtype=np.int64),
                    "seed": np.array([episode.seed], dtype=np.int64),
                    "task": task_text,
                }
            )
        dataset.save_episode()
        meta.setdefault("episode_sources", []).append(episode.source)
        count += 1
    if dataset is None:
        raise EpisodeFormatError(str(root), "-", "episodes", "no episodes to write")
    dataset.finalize()
    (Path(root) / SWEET_META).write_text(json.dumps(meta, indent=2, default=_json_default))
    return count


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(type(obj))


def read_sweet_meta(root: Path) -> dict:
    path = Path(root) / SWEET_META
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a sweet episode dataset (missing {SWEET_META})")
    return json.loads(path.read_text())


def update_sweet_meta(root: Path, **values) -> dict:
    meta = read_sweet_meta(root)
    meta.update(values)
    path = Path(root) / SWEET_META
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(meta, indent=2, default=_json_default))
    os.replace(tmp, path)  # never a half-written sweet.json
    return meta


def open_dataset(root: Path, repo_id: str | None = None):
    """Open an episode dataset offline with lerobot's own loader."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text()) if (root / "meta" / "info.json").exists() else None
    if info is None:
        raise FileNotFoundError(f"{root}: no meta/info.json; not a LeRobotDataset")
    return LeRobotDataset(repo_id or root.name, root=root, video_backend="pyav")


def read_episodes(root: Path, task: str, with_images: bool = True, episodes: list[int] | None = None) -> list[Episode]:
    """Load episodes back from a LeRobotDataset written by :func:`write_episodes`."""
    dataset = open_dataset(root)
    source = str(root)
    hf = dataset.hf_dataset
    columns = [c for c in hf.column_names if c != IMAGE_KEY or with_images]
    # arrow, not datasets' numpy/torch formatters: those cast float64 to float32, and the sim
    # states must come back bit for bit
    table = hf.with_format("arrow", columns=[c for c in columns if c != IMAGE_KEY])
    meta = read_sweet_meta(root)
    sources = meta.get("episode_sources", [])
    splits = meta.get("splits", [])
    out = []
    ep_meta = dataset.meta.episodes
    wanted = range(dataset.meta.total_episodes) if episodes is None else episodes
    for ep in wanted:
        start, stop = int(ep_meta[ep]["dataset_from_index"]), int(ep_meta[ep]["dataset_to_index"])
        chunk = table[start:stop]
        rows = {}
        for name in ("observation.sim_state", "action", "phase", "observation.state", "observation.object_pose",
                     "observation.eef_pos_f64", "seed"):
            if name not in chunk.column_names:
                raise EpisodeFormatError(source, ep, name, "missing from the dataset")
            rows[name] = np.stack(chunk.column(name).to_numpy(zero_copy_only=False))
        if with_images:
            # lerobot's transform yields float CHW in [0, 1] from the lossless PNGs: exact back to uint8
            frames = hf.select_columns([IMAGE_KEY])[start:stop][IMAGE_KEY]
            images = np.stack([(f.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8) for f in frames])
        else:
            images = np.zeros((stop - start, 0, 0, 3), dtype=np.uint8)
        state = rows["observation.state"].astype(np.float64)
        pose = rows["observation.object_pose"].astype(np.float64)
        episode = Episode(
            task=task,
            seed=int(rows["seed"][0].item()),
            images=images,
            eef_pos=rows["observation.eef_pos_f64"].astype(np.float64),
            eef_quat=state[:, 3:7],
            gripper_qpos=state[:, 7:9],
            actions=rows["action"].astype(np.float64),
            object_pos=pose[:, :3],
            object_quat=pose[:, 3:7],
            sim_states=rows["observation.sim_state"].astype(np.float64),
            phases=rows["phase"].reshape(-1).astype(np.int64),
            source=sources[ep] if ep < len(sources) else source,
            meta={"episode_index": ep, "split": splits[ep] if ep < len(splits) else "train"},
        )
        episode.validate(source, ep)
        out.append(episode)
    return out
