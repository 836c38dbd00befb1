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
    """LeRobot features of a simulated episode dataset."""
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


def recorded_features(image_size: int, proprio_dim: int, action_dim: int, has_eef_pose: bool) -> dict:
    """LeRobot features of a recorded (real-robot) episode dataset: no simulator state, object pose or
    phases; proprioception and actions as recorded; the end-effector pose where the recording has one."""
    features = {
        IMAGE_KEY: {"dtype": "image", "shape": (image_size, image_size, 3),
                    "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (proprio_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
        "observation.gripper_command": {"dtype": "float32", "shape": (1,), "names": ["gripper_command"]},
        "seed": {"dtype": "int64", "shape": (1,), "names": ["reset_seed"]},
    }
    if has_eef_pose:
        features["observation.eef_pose_f64"] = {"dtype": "float64", "shape": (7,),
                                                "names": ["x", "y", "z", "qx", "qy", "qz", "qw"]}
    return features


def _layout(episode: Episode) -> tuple:
    if episode.simulated:
        return ("simulated", episode.images.shape[1], episode.sim_states.shape[1])
    return ("recorded", episode.images.shape[1], episode.proprio.shape[1], episode.actions.shape[1],
            episode.eef_pos is not None)


def _frame(episode: Episode, t: int, task_text: str) -> dict:
    frame = {
        IMAGE_KEY: episode.images[t],
        "observation.state": episode.state[t].astype(np.float32),
        "action": episode.actions[t].astype(np.float32),
        "observation.gripper_command": np.array([episode.gripper_command[t]], dtype=np.float32),
        "seed": np.array([episode.seed], dtype=np.int64),
        "task": episode.meta.get("task_text", task_text),
    }
    if episode.simulated:
        frame.update({
            "observation.object_pose": np.concatenate([episode.object_pos[t],
                                                       episode.object_quat[t]]).astype(np.float32),
            "observation.sim_state": episode.sim_states[t].astype(np.float64),
            "observation.eef_pos_f64": episode.eef_pos[t].astype(np.float64),
            "phase": np.array([episode.phases[t]], dtype=np.int64),
        })
    elif episode.eef_pos is not None:
        frame["observation.eef_pose_f64"] = np.concatenate([episode.eef_pos[t], episode.eef_quat[t]]).astype(np.float64)
    return frame


def write_episodes(
    episodes: Iterable[Episode],
    root: Path,
    repo_id: str,
    task_text: str,
    extra_meta: dict | None = None,
    progress: bool = True,
    fps: int = FPS,
    robot_type: str = "panda",
) -> int:
    """Write episodes (with images) as a new LeRobotDataset at ``root`` (which must not exist).

    Returns the number of episodes written.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = None
    count = 0
    meta: dict = dict(extra_meta or {})
    per_episode: dict[str, list] = {}
    for episode in tqdm(episodes, desc=f"writing {repo_id}", disable=not progress):
        episode.validate(str(root), count)
        layout = _layout(episode)
        if dataset is None:
            features = (episode_features(layout[1], layout[2]) if episode.simulated
                        else recorded_features(*layout[1:]))
            dataset = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=features, root=root,
                                            robot_type=robot_type, use_videos=False)
            first = layout
            meta.setdefault("image_size", int(layout[1]))
            meta.setdefault("kind", layout[0])
        elif layout != first:
            raise EpisodeFormatError(str(root), count, "episode", f"layout {layout} (kind, image side, state/action "
                                     f"sizes) differs from the first episode's {first}: one dataset, one layout")
        for t in range(len(episode)):
            dataset.add_frame(_frame(episode, t, task_text))
        dataset.save_episode()
        meta.setdefault("episode_sources", []).append(episode.source)
        for key in ("scene", "split"):  # per-episode facts a source brings (scene id, split), aligned by episode
            per_episode.setdefault(f"{key}s", []).append(episode.meta.get(key))
        if not episode.simulated:  # how the recording was read: action origin, measured fps, dropped frames
            facts = ("actions", "fps", "frames_dropped", "start_time_ns")
            meta.setdefault("episode_facts", []).append({k: episode.meta[k] for k in facts if k in episode.meta})
        count += 1
    if dataset is None:
        raise EpisodeFormatError(str(root), "-", "episodes", "no episodes to write")
    dataset.finalize()
    meta.update({k: v for k, v in per_episode.items() if any(x is not None for x in v)})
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


def camera_matrix_of(meta: dict) -> np.ndarray | None:
    """The dataset's (3, 4) world -> pixel matrix, or None for a recording without a calibration."""
    matrix = meta.get("camera_matrix")
    return None if matrix is None else np.asarray(matrix, dtype=np.float64)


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
    tasks = dataset.meta.tasks
    task_texts = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}
    # arrow, not datasets' numpy/torch formatters: those cast float64 to float32, and the sim
    # states must come back bit for bit
    table = hf.with_format("arrow", columns=[c for c in columns if c != IMAGE_KEY])
    meta = read_sweet_meta(root)
    sources = meta.get("episode_sources", [])
    splits = meta.get("splits", [])
    scenes = meta.get("scenes", [])
    out = []
    ep_meta = dataset.meta.episodes
    wanted = range(dataset.meta.total_episodes) if episodes is None else episodes
    for ep in wanted:
        start, stop = int(ep_meta[ep]["dataset_from_index"]), int(ep_meta[ep]["dataset_to_index"])
        chunk = table[start:stop]
        rows = {}
        simulated = "observation.sim_state" in chunk.column_names
        names = ["action", "observation.state", "seed", "observation.gripper_command", "task_index"]
        names += (["observation.sim_state", "phase", "observation.object_pose", "observation.eef_pos_f64"] if simulated
                  else [c for c in ("observation.eef_pose_f64",) if c in chunk.column_names])
        for name in names:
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
        episode_meta = {"episode_index": ep, "split": splits[ep] if ep < len(splits) else "train",
                        "task_text": task_texts.get(int(rows["task_index"].reshape(-1)[0]), "")}
        if ep < len(scenes):
            episode_meta["scene"] = scenes[ep]
        common = dict(task=task, seed=int(rows["seed"][0].item()), images=images,
                      actions=rows["action"].astype(np.float64), source=sources[ep] if ep < len(sources) else source,
                      meta=episode_meta)
        if simulated:
            pose = rows["observation.object_pose"].astype(np.float64)
            episode = Episode(
                **common,
                eef_pos=rows["observation.eef_pos_f64"].astype(np.float64),
                eef_quat=state[:, 3:7],
                gripper_qpos=state[:, 7:9],
                object_pos=pose[:, :3],
                object_quat=pose[:, 3:7],
                sim_states=rows["observation.sim_state"].astype(np.float64),
                phases=rows["phase"].reshape(-1).astype(np.int64),
            )
        else:
            eef = rows.get("observation.eef_pose_f64")
            episode = Episode(**common, proprio=state,
                              gripper_signal=rows["observation.gripper_command"].reshape(-1).astype(np.float64),
                              eef_pos=None if eef is None else eef[:, :3],
                              eef_quat=None if eef is None else eef[:, 3:7])
        episode.validate(source, ep)
        out.append(episode)
    return out
