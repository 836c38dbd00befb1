"""Keyframes proposed from what any robot records, for episodes without annotations.

Signals: the gripper signal (open/close transitions) and, where the recording has an end-effector
pose, its speed. The task spec says which gripper transition each keyframe ends (``open->closed``,
``closed->closed``, ``closed->open``); the proposer walks them in order:

- a keyframe that ends a gripper change (``open->closed``, ``closed->open``) is the last frame of the
  arm's rest after the change (the grasp or release has settled), or ``settle_s`` after it without a
  pose; of several grasps (a failed one retried) the last one that a later release follows counts;
- a keyframe inside one gripper state (``closed->closed``: carry, lift) is the last frame before the
  next gripper change when another keyframe follows it, else the first speed minimum after the
  segment's peak speed (the arm has arrived), or the last frame without a pose.

Arrows then come from the gripper's projected track when a camera calibration is given
(:func:`sweet_pipeline.keyframes.annotate.build_transitions`); without one, a person supplies them
(an annotation file). The agreement with the simulator's phase keyframes is measured by
``python -m benchmarks.keyframe_proposer`` (docs/BENCHMARKS.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sweet_pipeline.data.schema import Episode, EpisodeFormatError
from sweet_pipeline.tasks import TaskSpec


@dataclass(frozen=True)
class ProposerSettings:
    still_fraction: float = 0.25  # speed below this fraction of the episode's moving speed counts as still
    settle_s: float = 0.5  # without a pose: a gripper change settles this long after the command
    smooth_frames: int = 3  # moving-average window on the speed


def _speed(episode: Episode, smooth: int) -> np.ndarray | None:
    if episode.eef_pos is None:
        return None
    step = np.linalg.norm(np.diff(episode.eef_pos, axis=0), axis=1)
    speed = np.concatenate([step, step[-1:]])
    if smooth > 1:
        speed = np.convolve(speed, np.ones(smooth) / smooth, mode="same")
    return speed


def gripper_events(closed: np.ndarray) -> list[tuple[int, str]]:
    """(frame, 'close' | 'open'): the first frame of each new gripper state."""
    change = np.flatnonzero(np.diff(closed.astype(np.int8))) + 1
    return [(int(t), "close" if closed[t] else "open") for t in change]


def propose_keyframes(spec: TaskSpec, episode: Episode, fps: float, episode_id: object = None,
                      settings: ProposerSettings = ProposerSettings()) -> list[int]:
    """k_0 = 0, then one frame per keyframe of ``spec``; raises naming the episode when a transition the
    spec expects never happens."""
    n = len(episode)
    closed = episode.gripper_command > 0
    events = gripper_events(closed)
    speed = _speed(episode, settings.smooth_frames)
    still = None
    if speed is not None:
        moving = speed[speed > np.percentile(speed, 25)]
        still = settings.still_fraction * (float(np.median(moving)) if moving.size else 0.0)
    where = episode.source
    episode_id = episode.meta.get("episode_index", "-") if episode_id is None else episode_id
    indices = [0]
    for m, kf in enumerate(spec.keyframes):
        prev = indices[-1]
        before, after = kf.gripper_transition.split("->")
        if before != after:
            kind = "close" if after == "closed" else "open"
            hits = [t for t, k in events if k == kind and t > prev]
            if not hits:
                raise EpisodeFormatError(where, episode_id, "gripper", f"keyframe {m + 1} ({kf.text!r}) ends a "
                                         f"gripper {kind}, but the gripper does not {kind} after frame {prev}")
            if kind == "close":  # a failed grasp is retried: the last attempt (that a later release follows) counts
                opens_later = any(k.gripper_transition == "closed->open" for k in spec.keyframes[m + 1:])
                usable = [h for h in hits if not opens_later or any(k == "open" and e > h for e, k in events)]
                t = (usable or hits)[-1]
            else:
                t = hits[0]
            # the settle never runs past the next gripper change, and leaves a frame before it for a same-state
            # keyframe that ends there (carry, then release)
            following = spec.keyframes[m + 1].gripper_transition.split("->") if m + 1 < len(spec.keyframes) else None
            room = int(following is not None and following[0] == following[1])
            limit = min([e - 1 - room for e, _ in events if e > t] + [n - 1])
            settle = t + int(round(settings.settle_s * fps))
            if speed is None:
                frame = settle
            else:  # the arm comes to rest while the fingers move; the keyframe is its last still frame
                rest = np.flatnonzero(speed[t:limit + 1] < still)
                if rest.size == 0:
                    frame = settle
                else:
                    moving_again = np.flatnonzero(speed[t + rest[0]:limit + 1] > still)
                    frame = t + int(rest[0]) + int(moving_again[0]) - 1 if moving_again.size else limit
            indices.append(int(np.clip(frame, t, limit)))
            continue
        later_change = m + 1 < len(spec.keyframes)
        if later_change:
            nxt = spec.keyframes[m + 1].gripper_transition.split("->")
            kind = "close" if nxt[1] == "closed" else "open"
            hits = [t for t, k in events if k == kind and t > prev]
            if nxt[0] != nxt[1] and hits:
                indices.append(max(prev + 1, hits[0] - 1))
                continue
        if speed is None:
            indices.append(n - 1)
            continue
        segment = speed[prev + 1:]
        if segment.size == 0:
            raise EpisodeFormatError(where, episode_id, "keyframes", f"keyframe {m + 1} ({kf.text!r}): no frames "
                                     f"left after frame {prev}")
        peak = int(np.argmax(segment))
        stops = np.flatnonzero(segment[peak:] < still)
        indices.append(prev + 1 + peak + int(stops[0]) if stops.size else n - 1)
    if any(b <= a for a, b in zip(indices, indices[1:])):
        raise EpisodeFormatError(where, episode_id, "keyframes", f"proposed frames {indices} are not increasing")
    return indices


def annotate_from_proposal(spec: TaskSpec, episode: Episode, episode_index: int, camera_matrix, image_size: int,
                           fps: float, settings: ProposerSettings = ProposerSettings()):
    """An annotation of a recorded episode: proposed keyframes, the spec's texts, and cues from the
    gripper's projected track; raises naming the episode when the cue cannot be computed (no calibration
    or no end-effector pose): then a person supplies it in an annotation file."""
    from sweet_pipeline.keyframes.annotate import EpisodeAnnotation, build_transitions, gripper_image_points

    if camera_matrix is None or episode.eef_pos is None:
        missing = "camera calibration (camera_matrix)" if camera_matrix is None else "end-effector pose"
        raise EpisodeFormatError(episode.source, episode_index, "camera_matrix" if camera_matrix is None else "eef_pos",
                                 f"no {missing}: the arrow cues cannot be projected; give an annotation file "
                                 "(annotations_dir/<task>.json, e.g. from the release layout) or a calibration")
    keyframes = propose_keyframes(spec, episode, fps, episode_index, settings)
    points = gripper_image_points(episode, np.asarray(camera_matrix), image_size)
    return EpisodeAnnotation(task=spec.name, episode_index=episode_index, seed=episode.seed, num_frames=len(episode),
                             transitions=build_transitions(spec, episode, keyframes, points), source="proposer")
