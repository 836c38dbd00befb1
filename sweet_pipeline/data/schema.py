"""The in-memory episode: per-step arrays, validated with errors that name file, episode and field.

Two kinds share one record. A *simulated* episode (scripted expert or robomimic replay) carries the
MuJoCo state, the object pose and phase labels, so it can be re-rendered, probed and replayed in
closed loop. A *recorded* episode (a LeRobot directory, MCAP logs) has only what a real robot logs:
frames, end-effector pose, gripper and actions; its sim-only fields are ``None`` and every consumer
that needs them asks through :meth:`Episode.require`, which names what is missing and why.
"""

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


def finger_opening(gripper_qpos: np.ndarray) -> np.ndarray:
    """Opening between the two fingers (m; ~0.08 fully open on the Panda) from robosuite's finger joint
    positions (..., 2): the left joint minus the right one."""
    gripper_qpos = np.asarray(gripper_qpos)
    return gripper_qpos[..., 0] - gripper_qpos[..., 1]


def before_first_close(gripper_command: np.ndarray) -> np.ndarray:
    """(T,) bool: the frames before the first close command (> 0), an episode's reset frames, where the Panda's
    fingers are still opening from half-open (~0.04 m) under an open command."""
    return np.cumsum(np.asarray(gripper_command) > 0.0) == 0


@dataclass
class Episode:
    """One demonstration. Step t holds the observation before action t (T frames, T actions)."""

    task: str
    seed: int  # the reset seed (-1 when imported and unknown)
    images: np.ndarray  # (T, H, W, 3) uint8, agentview, upright
    actions: np.ndarray  # (T, 7) OSC_POSE delta + gripper (simulated); (T, A) as recorded (real)
    eef_pos: np.ndarray | None = None  # (T, 3) world frame; None when a recording has no end-effector pose
    eef_quat: np.ndarray | None = None  # (T, 4) xyzw
    gripper_qpos: np.ndarray | None = None  # (T, 2) finger joints; simulated only
    object_pos: np.ndarray | None = None  # (T, 3); simulated only
    object_quat: np.ndarray | None = None  # (T, 4); simulated only
    sim_states: np.ndarray | None = None  # (T, S) flattened MuJoCo state, float64: re-render at any size
    phases: np.ndarray | None = None  # (T,) int, index into TaskSpec.phases; simulated only
    source: str = "expert"
    meta: dict = field(default_factory=dict)
    # recorded episodes: (T,) gripper, -1 open .. +1 closed, from the recorded gripper position (the last
    # action dimension need not be the gripper), and (T, P) proprioception as recorded
    gripper_signal: np.ndarray | None = None
    proprio: np.ndarray | None = None
    # (T, H, W, 3) uint8, robosuite's eye-in-hand view, upright: rendered from sim_states when a predictor
    # observes it (not stored with the dataset)
    wrist_images: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def simulated(self) -> bool:
        """Whether the episode carries simulator state (re-renderable, usable in closed loop)."""
        return self.sim_states is not None

    def require(self, name: str, purpose: str) -> np.ndarray:
        """A sim-only field, or an error naming the episode, the field and what needed it."""
        value = getattr(self, name)
        if value is None:
            raise EpisodeFormatError(self.source, self.meta.get("episode_index", "-"), name,
                                     f"recorded episode without {name}; {purpose} needs simulated episodes "
                                     "(scripted or robomimic sources)")
        return value

    @property
    def gripper_command(self) -> np.ndarray:
        """(T,) gripper, -1 open .. +1 closed: the recorded gripper signal, else the last action dimension."""
        return self.gripper_signal if self.gripper_signal is not None else self.actions[:, -1]

    @property
    def state(self) -> np.ndarray:
        """Proprioception: (T, 9) eef position, eef quaternion, finger joints (simulated); as recorded otherwise."""
        if self.proprio is not None:
            return self.proprio
        return np.concatenate([self.eef_pos, self.eef_quat, self.gripper_qpos], axis=1)

    def validate(self, source: str, episode: str | int) -> None:
        """Check shapes and dtypes; raise :class:`EpisodeFormatError` naming what is wrong."""
        n = len(self)
        if n == 0:
            raise EpisodeFormatError(source, episode, "actions", "episode has no steps")
        sim = self.simulated
        expected = {
            "images": (n, None, None, 3),
            "eef_pos": (n, 3),
            "eef_quat": (n, 4),
            "gripper_qpos": (n, 2),
            "actions": (n, ACTION_DIM) if sim else (n, None),
            "object_pos": (n, 3),
            "object_quat": (n, 4),
            "sim_states": (n, None),
            "phases": (n,),
            "gripper_signal": (n,),
            "proprio": (n, None),
        }
        needed = ("eef_pos", "eef_quat", "gripper_qpos", "object_pos", "object_quat", "phases") if sim \
            else ("gripper_signal", "proprio")
        for name, shape in expected.items():
            arr = getattr(self, name)
            if arr is None:
                if name in needed:
                    kind = "simulated" if sim else "recorded"
                    raise EpisodeFormatError(source, episode, name, f"missing from a {kind} episode")
                continue
            if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                raise EpisodeFormatError(source, episode, name, f"shape {arr.shape}, expected {shape}")
        if self.images.dtype != np.uint8:
            raise EpisodeFormatError(source, episode, "images", f"dtype {self.images.dtype}, expected uint8")
        if self.images.shape[1] != self.images.shape[2]:
            raise EpisodeFormatError(source, episode, "images", f"not square: {self.images.shape[1:3]}")
        if not sim and (self.eef_pos is None) != (self.eef_quat is None):
            raise EpisodeFormatError(source, episode, "eef_pos" if self.eef_pos is None else "eef_quat",
                                     "an end-effector pose needs both position and orientation")
        for name in ("actions", "eef_pos", "eef_quat", "sim_states", "gripper_signal", "proprio"):
            if getattr(self, name) is not None and not np.isfinite(getattr(self, name)).all():
                raise EpisodeFormatError(source, episode, name, "contains NaN or inf")
