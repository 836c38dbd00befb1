"""The drop folder: a sensor that turns new or changed recordings into imported_recordings partitions (one
run key per fingerprint), their import, and a task that reads every imported recording of its own."""

import json
import shutil

import pytest
from dagster import AssetKey, DagsterInstance, build_sensor_context, materialize
from recordings import make_mcap, make_openpi_dataset

from assets.definitions import build_definitions
from assets.episodes import raw_episodes
from assets.recordings import imported_recordings
from resources import ArtifactStore, resources_for_deployment
from sweet_pipeline.data.drop_folder import recording_kind, scan
from sweet_pipeline.data.lerobot_io import read_episodes

DROP_IMPORT = {"task": "can", "image_topic": "/camera", "state_topic": "/ee_pose", "gripper_topic": "/gripper",
               "gripper_open": 0.04, "gripper_closed": 0.0}


def test_what_a_drop_folder_entry_is(tmp_path):
    make_mcap(tmp_path / "a.mcap")
    make_openpi_dataset(tmp_path / "droid_copy", episodes=1)
    (tmp_path / "notes.txt").write_text("not a recording")
    (tmp_path / ".partial.mcap").write_bytes(b"")
    (tmp_path / "demo.hdf5").write_bytes(b"")
    assert {p.name: recording_kind(p) for p in tmp_path.iterdir()} == {
        "a.mcap": "mcap", "droid_copy": "lerobot", "notes.txt": None, ".partial.mcap": "mcap", "demo.hdf5": "robomimic"}
    assert set(scan(tmp_path)) == {"a.mcap", "droid_copy", "demo.hdf5"}  # hidden entries are ignored
    assert scan(tmp_path / "absent") == {}


@pytest.fixture
def drop(tmp_path):
    folder = tmp_path / "drop"
    folder.mkdir()
    home = tmp_path / "home"
    overrides = {"drop_folder": str(folder), "drop_import": DROP_IMPORT,
                 "episode_sources": {"can": {"kind": "recordings", "heldout": 1}}}
    return folder, home, overrides


def test_the_sensor_requests_one_run_per_new_or_changed_recording(drop):
    folder, home, overrides = drop
    defs = build_definitions("tiny", str(home), overrides=overrides)
    instance = DagsterInstance.ephemeral()
    sensor = defs.get_sensor_def("sweet_recordings")
    assert sensor.minimum_interval_seconds == 60
    empty = sensor(build_sensor_context(instance=instance))
    assert not empty.run_requests and "no new recordings" in empty.skip_reason.skip_message
    make_mcap(folder / "a.mcap", open_at=10, frames=14)
    make_mcap(folder / "b.mcap", open_at=10, frames=14)
    first = sensor(build_sensor_context(instance=instance))
    assert [r.partition_key for r in first.run_requests] == ["a.mcap", "b.mcap"]
    assert first.dynamic_partitions_requests[0].partition_keys == ["a.mcap", "b.mcap"]
    instance.add_dynamic_partitions("recordings", ["a.mcap", "b.mcap"])
    again = sensor(build_sensor_context(instance=instance, cursor=first.cursor))
    assert not again.run_requests  # nothing new: no run
    make_mcap(folder / "b.mcap", open_at=9, frames=14)  # b changed: re-imported, no new partition
    changed = sensor(build_sensor_context(instance=instance, cursor=first.cursor))
    assert [r.partition_key for r in changed.run_requests] == ["b.mcap"] and not changed.dynamic_partitions_requests
    assert changed.run_requests[0].run_key != first.run_requests[1].run_key
    assert json.loads(changed.cursor).keys() == {"a.mcap", "b.mcap"}


def test_imported_recordings_feed_the_task_that_reads_them(drop):
    folder, home, overrides = drop
    for name in ("a.mcap", "b.mcap"):
        make_mcap(folder / name, open_at=10, frames=14, pauses=True)
    shutil.copytree(make_openpi_dataset(folder.parent / "src", episodes=1), folder / "droid_copy")
    instance = DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("recordings", ["a.mcap", "b.mcap", "droid_copy"])
    resources = resources_for_deployment("tiny", str(home), overrides)
    for name in ("a.mcap", "b.mcap"):
        assert materialize([imported_recordings], partition_key=name, instance=instance, resources=resources).success
    # a LeRobot copy read with MCAP keys: refused by name in the run, nothing written
    bad = materialize([imported_recordings], partition_key="droid_copy", instance=instance, resources=resources,
                      raise_on_error=False)
    assert not bad.success
    store = ArtifactStore(root=str(home))
    assert store.partitions("imported_recordings") == ["a.mcap", "b.mcap"]
    result = materialize([imported_recordings, raw_episodes], selection=[AssetKey("raw_episodes")],
                         partition_key="can", instance=instance, resources=resources)
    assert result.success
    meta = result.asset_materializations_for_node("raw_episodes")[0].metadata
    assert meta["source"].value == "recordings" and meta["episodes"].value == 1 and meta["heldout_episodes"].value == 1
    episodes = read_episodes(store.path("raw_episodes", "can") / "dataset", "can", with_images=False)
    assert [e.source for e in episodes] == ["mcap:a.mcap", "mcap:b.mcap"]
