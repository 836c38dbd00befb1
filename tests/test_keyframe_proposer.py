"""The keyframe proposer: gripper transitions and end-effector speed, against the simulator's phases."""

from dataclasses import replace

import numpy as np
import pytest

from sweet_pipeline.data.schema import Episode, EpisodeFormatError
from sweet_pipeline.keyframes.annotate import keyframes_from_phases
from sweet_pipeline.keyframes.proposer import annotate_from_proposal, propose_keyframes
from sweet_pipeline.tasks import get_task_spec


def test_proposal_agrees_with_the_phase_keyframes_on_scripted_lift(lift_episodes):
    spec = get_task_spec("lift")
    for e in lift_episodes:
        truth = keyframes_from_phases(spec, e.phases, e.source, 0)
        with_pose = propose_keyframes(spec, e, fps=20)
        gripper_only = propose_keyframes(spec, replace(e, eef_pos=None), fps=20)
        assert with_pose[0] == 0 and np.abs(np.subtract(with_pose, truth)).max() <= 3
        assert np.abs(np.subtract(gripper_only, truth)).max() <= 8


def _recorded(closed: list[int], pos: np.ndarray | None) -> Episode:
    n = len(closed)
    return Episode(task="can", seed=-1, images=np.zeros((n, 8, 8, 3), np.uint8), actions=np.zeros((n, 4)),
                   proprio=np.zeros((n, 1)), gripper_signal=np.where(np.asarray(closed) > 0, 1.0, -1.0),
                   eef_pos=pos, eef_quat=None if pos is None else np.tile([0, 0, 0, 1.0], (n, 1)), source="test.mcap",
                   meta={"episode_index": 3})


def test_a_retried_grasp_counts_once_and_the_last_attempt_wins():
    spec = get_task_spec("can")
    #        approach | failed grasp | reopen | real grasp ..................... | release
    closed = [0] * 5 + [1] * 3 + [0] * 4 + [1] * 10 + [0] * 6
    keyframes = propose_keyframes(spec, _recorded(closed, None), fps=4)  # settle 0.5 s = 2 frames
    assert keyframes == [0, 14, 21, 24]


def test_missing_transition_and_missing_calibration_are_named():
    spec = get_task_spec("can")
    with pytest.raises(EpisodeFormatError, match="episode 3.*does not open after frame"):
        propose_keyframes(spec, _recorded([0] * 4 + [1] * 10, None), fps=4)
    episode = _recorded([0] * 4 + [1] * 6 + [0] * 4, np.zeros((14, 3)))
    with pytest.raises(EpisodeFormatError, match="no camera calibration.*annotation file"):
        annotate_from_proposal(spec, episode, 3, None, 64, fps=4)
