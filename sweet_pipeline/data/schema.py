"""The in-memory episode: per-step arrays, validated with errors that name file, episode and field."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sweet_pipeline.errors import InputError

ACTION_DIM = 7
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_qx", "eef_qy", "eef_qz", "eef_qw", "finger_left", "finger_right"]


class EpisodeFormatError(InputError):
    """Bad episode data; the message names the source file, the episode and the field."""

    def __init__(self, source: str, episode: str | int, field_name: str, problem: str) -> None:
        super().__init__(source, problem, episode, field_name)
        self.source, self.field_name = source, field_name


@dataclass
class Episode:
    """One demonstration. Step t holds the observation before action t (T frames, T actions)."""

    task: str
    seed: int  # the reset seed (-1 when imported and unknown)
    images: np.ndarray  # (T, H, W, 3) uint8, agentview, upright
    eef_pos: np.ndarray  # (T, 3)
    eef_quat: np.ndarray  # (T, 4) xyzw
    gripper_qpos: np.ndarray  # (T, 2)
    actions: np.ndarray  # (T, 7) OSC_POSE delta + gripper
    object_pos: np.ndarray  # (T, 3)
    object_quat: np.ndarray  # (T, 4)
    sim_states: np.ndarray  # (T, S) flattened MuJoCo state, float64: re-render at any size
    phases: np.ndarray  # (T,) int, index into TaskSpec.phases
    source: str = "expert"
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def gripper_command(self) -> np.ndarray:
        """(T,) commanded gripper, -1 open .. +1 closed (last action dimension)."""
        return self.actions[:, -1]

    @property
    def state(self) -> np.ndarray:
        """Proprioception (T, 9): eef position, eef quaternion, finger joint positions."""
        return np.concatenate([self.eef_pos, self.eef_quat, self.gripper_qpos], axis=1)

    def validate(self, source: str, episode: str | int) -> None:
        """Check shapes and dtypes; raise :class:`EpisodeFormatError` naming what is wrong."""
        n = len(self)
        if n == 0:
            raise EpisodeFormatError(source, episode, "actions", "episode has no steps")
        expected = {
            "images": (n, None, None, 3),
            "eef_pos": (n, 3),
            "eef_quat": (n, 4),
            "gripper_qpos": (n, 2),
            "actions": (n, ACTION_DIM),
            "object_pos": (n, 3),
            "object_quat": (n, 4),
            "sim_states": (n, None),
            "phases": (n,),
        }
        for name, shape in expected.items():
            arr = getattr(self, name)
            if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                raise EpisodeFormatError(source, episode, name, f"shape {arr.shape}, expected {shape}")
        if self.images.dtype != np.uint8:
            raise EpisodeFormatError(source, episode, "images", f"dtype {self.images.dtype}, expected uint8")
        if self.images.shape[1] != self.images.shape[2]:
            raise EpisodeFormatError(source, episode, "images", f"not square: {self.images.shape[1:3]}")
        for name in ("actions", "eef_pos", "sim_states"):
            if not np.isfinite(getattr(self, name)).all():
                raise EpisodeFormatError(source, episode, name, "contains NaN or inf")
