"""robomimic import, tested on a robomimic-format file written from our own expert episode (the real
datasets cannot be downloaded here): same layout, same keys, the env's own model XML."""

import json

import h5py
import numpy as np
import pytest

from sweet_pipeline.cli import main as sweet
from sweet_pipeline.data.lerobot_io import read_episodes
from sweet_pipeline.data.robomimic import import_robomimic
from sweet_pipeline.data.schema import EpisodeFormatError
from sweet_pipeline.keyframes.annotate import keyframes_from_phases
from sweet_pipeline.tasks import get_task_spec


def write_robomimic(path, sim, episodes, drop=None):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"]}})
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            # the task's own MJCF (robosuite's env.model); MuJoCo's get_xml() returns the last model
            # parsed in the process, which may be another task's
            g.attrs["model_file"] = sim.env.model.get_xml()
            g.attrs["num_samples"] = len(ep)
            if drop != "states":
                g.create_dataset("states", data=ep.sim_states)
            if drop != "actions":
                g.create_dataset("actions", data=ep.actions)
            g.create_group("obs").create_dataset("robot0_eef_pos", data=ep.eef_pos)


@pytest.fixture(scope="module")
def rm_file(tmp_path_factory, lift_sim, lift_episodes):
    path = tmp_path_factory.mktemp("rm") / "lift_ph.hdf5"
    write_robomimic(path, lift_sim, lift_episodes)
    return path


def test_replay_renders_the_same_frames_and_finds_the_keyframes(rm_file, lift_sim, lift_episodes):
    spec = get_task_spec("lift")
    imported = list(import_robomimic(rm_file, spec, 64, sim=lift_sim))
    assert len(imported) == 2
    for got, ref in zip(imported, lift_episodes):
        # the model is rebuilt from the file's XML (robomimic's protocol); that moves a few edge
        # pixels (measured: 0.03 % of pixels differ, mean abs diff 0.0005), nothing more
        diff = np.abs(got.images.astype(int) - ref.images)
        assert (diff > 0).mean() < 0.005 and diff.mean() < 0.05
        # observations recomputed from the state vs those the env returned while stepping: sub-mm
        assert np.allclose(got.eef_pos, ref.eef_pos, atol=1e-3)
        derived = keyframes_from_phases(spec, got.phases, "x", 0)
        expert = keyframes_from_phases(spec, ref.phases, "x", 0)
        # from gripper command + object height alone, within a few frames of the expert's labels
        assert all(abs(a - b) <= 8 for a, b in zip(derived, expert)), (derived, expert)


@pytest.mark.parametrize("missing", ["states", "actions"])
def test_missing_key_names_file_demo_and_key(tmp_path, lift_sim, lift_episodes, missing):
    path = tmp_path / "broken.hdf5"
    write_robomimic(path, lift_sim, lift_episodes[:1], drop=missing)
    with pytest.raises(EpisodeFormatError, match=rf"broken.hdf5: episode demo_0: field 'data/demo_0/{missing}'"):
        list(import_robomimic(path, get_task_spec("lift"), 64, sim=lift_sim))


def test_wrong_shape_and_wrong_task(tmp_path, lift_sim, lift_episodes):
    ep = lift_episodes[0]
    bad = type(ep)(**{**ep.__dict__, "sim_states": ep.sim_states[:, :5]})
    path = tmp_path / "short.hdf5"
    write_robomimic(path, lift_sim, [bad])
    with pytest.raises(EpisodeFormatError, match=r"demo_0: field 'data/demo_0/states': state size 5"):
        list(import_robomimic(path, get_task_spec("lift"), 64, sim=lift_sim))
    with pytest.raises(EpisodeFormatError, match=r"env_name.*does not match task 'can'"):
        list(import_robomimic(path, get_task_spec("can"), 64))


def test_a_demo_whose_object_never_moves_is_refused_by_name(tmp_path, lift_sim, lift_episodes):
    ep = lift_episodes[0]
    addr = lift_sim.env.sim.model.get_joint_qpos_addr("cube_joint0")  # (start, end) of the cube's free joint
    states = ep.sim_states.copy()
    states[:, 1 + addr[0]:1 + addr[1]] = states[0, 1 + addr[0]:1 + addr[1]]  # [time, qpos..., qvel...]
    path = tmp_path / "still.hdf5"
    write_robomimic(path, lift_sim, [type(ep)(**{**ep.__dict__, "sim_states": states})])
    with pytest.raises(EpisodeFormatError, match=r"still.hdf5: episode demo_0: field 'object_pos': object never rises"):
        list(import_robomimic(path, get_task_spec("lift"), 64, sim=lift_sim))


def test_cli_import_writes_a_dataset(rm_file, tmp_path, capsys):
    out = tmp_path / "imported"
    assert sweet(["import", "robomimic", str(rm_file), "--task", "lift", "--out", str(out),
                  "--image-size", "64", "--max-demos", "1"]) == 0
    episodes = read_episodes(out, "lift")
    assert len(episodes) == 1 and episodes[0].source.endswith("#demo_0")
    assert sweet(["import", "robomimic", str(rm_file), "--task", "lift", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_a_robomimic_source_feeds_the_episodes_asset(rm_file, tmp_path):
    """``episode_sources.lift = {kind = "robomimic"}``: the demos are replayed by the asset itself, the last
    one held out, and the phase-derived keyframes follow."""
    from dagster import AssetKey, DagsterInstance

    from assets.definitions import build_definitions
    from resources import ArtifactStore

    defs = build_definitions("tiny", str(tmp_path / "home"), overrides={
        "episode_sources": {"lift": {"kind": "robomimic", "path": str(rm_file), "heldout": 1}}})
    job = defs.resolve_job_def("sweet_main").get_subset(
        asset_selection={AssetKey("raw_episodes"), AssetKey("keyframe_annotations")})
    result = job.execute_in_process(instance=DagsterInstance.ephemeral(), partition_key="lift")
    assert result.success
    meta = {e.asset_key.to_user_string(): e.materialization.metadata for e in result.get_asset_materialization_events()}
    assert meta["raw_episodes"]["source"].value == "robomimic" and meta["raw_episodes"]["simulated"].value is True
    assert meta["raw_episodes"]["episodes"].value == 1 and meta["raw_episodes"]["heldout_episodes"].value == 1
    assert meta["keyframe_annotations"]["source"].value == "phases"
    store = ArtifactStore(root=str(tmp_path / "home"))
    episodes = read_episodes(store.path("raw_episodes", "lift") / "dataset", "lift", with_images=False)
    assert [e.meta["split"] for e in episodes] == ["train", "heldout"]
    assert [e.source.rsplit("#", 1)[1] for e in episodes] == ["demo_0", "demo_1"]
