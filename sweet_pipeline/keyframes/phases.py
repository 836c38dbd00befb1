"""Phase labels derived from recorded data alone (for imported demos that have no expert labels).

Uses only the gripper command and the object's height, so it works on human teleoperation:
close command -> grasp; object rises 1 cm -> lift; (pick-and-place) open command -> release, which
ends once the fingers are open where finger joints are recorded.
The phase names come from the task spec; boundaries that matter for keyframes are the ends of
the keyframe phases (grasp, lift or lower, release).
"""

from __future__ import annotations

import numpy as np

from sweet_pipeline.data.schema import Episode, EpisodeFormatError, finger_opening
from sweet_pipeline.tasks import TaskSpec

LIFT_DELTA = 0.01  # metres the object must rise to count as lifted
RELEASE_FRAMES = 8  # frames after the open command that form the release, at least
RELEASE_WINDOW = 30  # frames after the open command in which the fingers' widest opening is looked for
RELEASE_OPEN_SHARE = 0.9  # the release ends once the fingers are this share of that widest opening


def derive_phases(spec: TaskSpec, episode: Episode, source: str, episode_id: object) -> np.ndarray:
    n = len(episode)
    closed = episode.gripper_command > 0
    z = episode.object_pos[:, 2]
    labels = np.zeros(n, dtype=np.int64)
    idx = spec.phase_index

    close_frames = np.flatnonzero(closed)
    if close_frames.size == 0:
        raise EpisodeFormatError(source, episode_id, "actions", "gripper is never commanded closed")
    t_close = int(close_frames[0])
    lifted = np.flatnonzero((z > z[0] + LIFT_DELTA) & (np.arange(n) > t_close))
    if lifted.size == 0:
        raise EpisodeFormatError(source, episode_id, "object_pos", "object never rises after the grasp")
    t_lift = int(lifted[0])
    # approach until the eef is within 3 cm (xy) of the object, then descend
    xy_gap = np.linalg.norm(episode.eef_pos[:t_close, :2] - episode.object_pos[:t_close, :2], axis=1)
    near = np.flatnonzero(xy_gap < 0.03)
    t_descend = int(near[0]) if near.size else t_close
    labels[:t_descend] = idx("approach")
    labels[t_descend:t_close] = idx("descend")
    labels[t_close:t_lift] = idx("grasp")

    if "release" not in spec.phases:  # lift-style task: lift to the highest point, then hold
        t_top = t_lift + int(np.argmax(z[t_lift:]))
        labels[t_lift : t_top + 1] = idx("lift")
        labels[t_top + 1 :] = idx(spec.phases[-1])
        return labels

    opened = np.flatnonzero(~closed & (np.arange(n) > t_lift))
    if opened.size == 0:
        raise EpisodeFormatError(source, episode_id, "actions", "gripper is never opened after the grasp")
    t_open = int(opened[0])
    carried = z[t_lift:t_open]
    high = np.flatnonzero(carried >= carried.max() - 0.01) + t_lift
    t_top, t_down = int(high[0]), int(high[-1])
    labels[t_lift:t_top] = idx("lift")
    labels[t_top : t_down + 1] = idx("transport")
    labels[t_down + 1 : t_open] = idx("lower")
    if t_down + 1 >= t_open:  # released at carry height: the last carried frame ends the move
        labels[t_open - 1] = idx("lower")
    t_released = min(n - 1, t_open + RELEASE_FRAMES - 1)
    if episode.gripper_qpos is not None:
        # the release keyframe must show an open gripper: fingers take ~13 frames to open in robosuite,
        # so 8 frames after the command still shows them closed on the object
        window = finger_opening(episode.gripper_qpos)[t_open : t_open + RELEASE_WINDOW]
        wide = np.flatnonzero(window >= RELEASE_OPEN_SHARE * window.max()) + t_open
        t_released = min(n - 1, max(t_released, int(wide[0])))
    labels[t_open : t_released + 1] = idx("release")
    labels[t_released + 1 :] = idx("retreat")
    return labels
