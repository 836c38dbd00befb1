"""The task-state probe reads the commanded gripper state from where the gripper is (issue #19)."""

import json

import numpy as np
import pytest
import torch

from sweet_pipeline.evaluation.probe import (
    ProbeConfig,
    TaskStateProbe,
    load_probe,
    probe_labels,
    read_task_state,
    save_probe,
)


def test_open_closed_labels_follow_the_command(lift_sim, lift_episodes):
    episode = lift_episodes[0]
    camera = lift_sim.camera_matrix()
    command = probe_labels(episode, camera, 64)["closed"]
    fingers = probe_labels(episode, camera, 64, closed_from="fingers")["closed"]
    assert np.array_equal(command, (episode.gripper_command > 0).astype(np.float32))
    # the fingers lag the command by the frames they take to close: the two labels differ there only
    assert 0 < (command != fingers).sum() < 0.25 * len(command)
    with pytest.raises(ValueError, match="closed_from"):
        probe_labels(episode, camera, 64, closed_from="width")


def test_a_probe_saved_before_the_readout_existed_loads_as_it_was(tmp_path):
    torch.manual_seed(0)
    old = TaskStateProbe(ProbeConfig(image_size=32, channels=8, closed_readout="mean"))
    save_probe(old, tmp_path)
    config = json.loads((tmp_path / "probe_config.json").read_text())
    config.pop("closed_readout")
    (tmp_path / "probe_config.json").write_text(json.dumps(config))
    loaded = load_probe(tmp_path)
    assert loaded.cfg.closed_readout == "mean"
    images = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3), np.uint8)
    a, b = read_task_state(old.eval(), images), read_task_state(loaded, images)
    assert np.allclose(a["points"], b["points"]) and np.array_equal(a["closed"], b["closed"])
    with pytest.raises(ValueError, match="closed_readout"):
        ProbeConfig(closed_readout="crop")
