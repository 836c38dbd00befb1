"""Nearest-demonstration replay (Table 2's simplest baseline): it picks the demo that started nearest and
reproduces it from the same initial state; from another state it reports how far that demo started."""

import numpy as np
import pytest

from sweet_pipeline.evaluation.replay_baseline import NearestDemoReplay, start_key, summarise


def test_replay_from_a_demos_own_state_picks_it_and_succeeds(lift_sim, lift_episodes):
    replay = NearestDemoReplay(lift_episodes)
    for index, seed in enumerate((1000, 1001)):
        result = replay.run(lift_sim, seed)
        assert result.demo_index == index and result.start_distance_m < 1e-6, result
        assert result.success and result.success_step <= result.steps, result
    summary = summarise([replay.run(lift_sim, 1000)])
    assert summary["successes"] == 1 and summary["wilson95"][1] == pytest.approx(1.0)


def test_replay_from_another_state_reports_the_start_distance(lift_sim, lift_episodes):
    replay = NearestDemoReplay(lift_episodes[:1])  # only seed 1000's demo to choose from
    result = replay.run(lift_sim, 1001)
    gap = np.linalg.norm(lift_episodes[0].object_pos[0, :2] - lift_episodes[1].object_pos[0, :2])
    assert result.demo_index == 0 and result.start_distance_m == pytest.approx(gap, abs=1e-6)


def test_yaw_counts_only_when_asked():
    pos = np.array([0.1, 0.2, 0.8])
    turned = np.array([0.0, 0.0, np.sin(0.5), np.cos(0.5)])  # xyzw, 1 rad about z
    assert len(start_key(pos, turned, with_yaw=False)) == 2
    key = start_key(pos, turned, with_yaw=True)
    assert np.arctan2(key[3], key[2]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="none of the 0 training episodes of the given episodes"):
        NearestDemoReplay([])


def test_episodes_without_actions_are_refused_naming_the_dataset_and_field(lift_episodes):
    from dataclasses import replace

    bare = [replace(e, actions=None) for e in lift_episodes]
    with pytest.raises(ValueError, match=r"2 training episodes of store/lift has .* \(fields missing: actions\)"):
        NearestDemoReplay(bare, source="store/lift")
