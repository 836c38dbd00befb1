"""Finger-swapped frames: a training frame re-rendered with the fingers in the other state.

From the agentview camera the Panda's fingers sit mostly under its hand: on Can, open and closed differ
in ~28 pixels of a 128 px frame (12 of them by more than 60 levels). On real frames the context gives
the state away (an arm descending over the can is open, one carrying it is closed), so a probe trained on
them learns the context, not the fingers: read on finger-swapped held-out frames its open/closed
agreement was 0.49 on Can, chance (docs/BENCHMARKS.md, thirtieth session). A pair, the real frame and the
same simulator state with the finger joints set to the other end, differs in the fingers only, so it
teaches them.

The joints are set directly, without physics: an object held between the fingers stays where it was, and
closed fingers may pass through it (hidden under the hand from this camera).
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from sweet_pipeline.data.schema import Episode, before_first_close, finger_opening
from sweet_pipeline.sim.env import SimEnv, project_points

OPEN_FINGERS = (0.04, -0.04)  # the Panda's finger joints fully open (opening 0.08 m) and fully closed
CLOSED_FINGERS = (0.0, 0.0)


def finger_joint_indexes(sim: SimEnv) -> np.ndarray:
    """qpos indexes of the gripper's two finger joints (robosuite keeps them per arm)."""
    indexes = sim.env.robots[0]._ref_gripper_joint_pos_indexes
    return np.asarray(indexes["right"] if isinstance(indexes, dict) else indexes)


def finger_swap_pairs(sim: SimEnv, episodes: list[Episode], per_episode: int, camera_matrix: np.ndarray,
                      closed_width: float, seed: int = 0, progress: bool = True) -> dict[str, np.ndarray]:
    """For ``per_episode`` random frames of each episode (not its half-open reset frames): the frame as recorded,
    then its simulator state re-rendered with the fingers set to the other end. Returns ``frames`` (2n, H, W, 3)
    uint8, pairs adjacent (real at even rows); ``points`` (2n, 2, 2) gripper and object image points, normalised (the
    same for both members); ``closed`` (2n,) what each frame shows: the real frame's finger opening below
    ``closed_width``, the swapped frame the other state."""
    rng = np.random.default_rng(seed)
    joints = finger_joint_indexes(sim)
    size = sim.image_size
    frames, points, closed = [], [], []
    for episode in tqdm(episodes, desc=f"{sim.spec.name}: finger-swapped frames", disable=not progress):
        states = episode.require("sim_states", "finger-swapped frames")
        obj = episode.require("object_pos", "finger-swapped frames")
        shows_closed = finger_opening(episode.gripper_qpos) < closed_width
        # not the reset frames (half-open fingers, ~0.04 m, before the first close command): closed by the width,
        # open by the command the probe's finger reader learns them as (``evaluation.probe.finger_reader_frames``)
        candidates = np.flatnonzero(~(before_first_close(episode.gripper_command) & shows_closed))
        sim.reset(episode.seed)  # as for the episode's own frames: a reset hides robosuite's visualisation sites
        for f in np.sort(rng.choice(candidates, min(per_episode, len(candidates)), replace=False)):
            sim.set_flat_state(states[f])
            qpos = sim.env.sim.data.qpos
            qpos[joints] = OPEN_FINGERS if shows_closed[f] else CLOSED_FINGERS
            sim.env.sim.forward()
            pts = project_points(np.stack([episode.eef_pos[f], obj[f]]), camera_matrix, size) / size
            frames += [episode.images[f], sim.render()]
            points += [pts, pts]
            closed += [float(shows_closed[f]), float(not shows_closed[f])]
    if not frames:
        raise ValueError(f"{sim.spec.name}: no frames to swap the fingers of")
    return {"frames": np.stack(frames), "points": np.stack(points).astype(np.float32),
            "closed": np.asarray(closed, np.float32)}
