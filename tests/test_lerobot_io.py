import numpy as np
import pytest

from sweet_pipeline.data.lerobot_io import IMAGE_KEY, read_episodes, read_sweet_meta, write_episodes
from sweet_pipeline.data.schema import EpisodeFormatError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, lift_episodes, lift_sim):
    root = tmp_path_factory.mktemp("ds") / "lift"
    write_episodes(lift_episodes, root, "sweet/lift", "Lift the red cube.",
                   extra_meta={"camera_matrix": lift_sim.camera_matrix(), "task": "lift"}, progress=False)
    return root


def test_round_trip_is_exact(dataset, lift_episodes):
    back = read_episodes(dataset, "lift")
    assert len(back) == 2
    for a, b in zip(lift_episodes, back):
        assert np.array_equal(a.images, b.images)
        assert np.array_equal(a.sim_states, b.sim_states)  # float64 kept bit for bit
        assert np.array_equal(a.phases, b.phases)
        assert np.allclose(a.actions, b.actions, atol=1e-6)
        assert a.seed == b.seed
    assert read_sweet_meta(dataset)["image_size"] == 64


def test_lerobot_loads_it_offline(dataset, lift_episodes, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    ds = LeRobotDataset("sweet/lift", root=dataset)
    assert ds.num_episodes == 2 and ds.num_frames == sum(len(e) for e in lift_episodes)
    item = ds[3]
    assert tuple(item[IMAGE_KEY].shape) == (3, 64, 64)
    assert "observation.sim_state" in item and "phase" in item


def test_state_re_renders_the_stored_frame(dataset, lift_sim):
    ep = read_episodes(dataset, "lift", episodes=[1])[0]
    lift_sim.set_flat_state(ep.sim_states[20])
    assert np.array_equal(lift_sim.render(), ep.images[20])


def test_bad_episode_names_source_episode_and_field(lift_episodes, tmp_path):
    bad = lift_episodes[0]
    broken = type(bad)(**{**bad.__dict__, "actions": bad.actions[:, :6]})
    with pytest.raises(EpisodeFormatError, match=r"episode 0: field 'actions': shape"):
        write_episodes([broken], tmp_path / "x", "sweet/x", "t", progress=False)
