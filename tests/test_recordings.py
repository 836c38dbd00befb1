"""Recorded (real-robot) data: a LeRobotDataset in openpi's DROID naming and MCAP logs, built here, read
through the library and the CLI, and every bad input refused by name."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from recordings import CLOSE_AT, FRAMES, make_mcap, make_openpi_dataset

from sweet_pipeline.cli import main
from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta
from sweet_pipeline.data.lerobot_source import PRESETS, read_lerobot
from sweet_pipeline.data.mcap_source import McapTopics, read_mcap_episode
from sweet_pipeline.data.sources import SourceSpec, assign_splits
from sweet_pipeline.errors import InputError

TOPICS = McapTopics(image="/camera", pose="/ee_pose", gripper="/gripper", gripper_open=0.04, gripper_closed=0.0)


@pytest.fixture(scope="module")
def openpi(tmp_path_factory) -> Path:
    return make_openpi_dataset(tmp_path_factory.mktemp("lerobot") / "droid_openpi")


@pytest.fixture(scope="module")
def good_mcap(tmp_path_factory) -> Path:
    return make_mcap(tmp_path_factory.mktemp("mcap") / "episode_000.mcap")


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


# --- LeRobot ------------------------------------------------------------------------------------------
def test_lerobot_openpi_naming_reads_frames_gripper_and_task_texts(openpi):
    summary, episodes = read_lerobot(openpi, PRESETS["droid-openpi"], 32)
    episodes = list(episodes)
    assert summary.episodes == 2 and summary.frames == 2 * FRAMES and summary.fps == 15
    for i, e in enumerate(episodes):
        assert not e.simulated and e.eef_pos is None and len(e) == FRAMES
        assert e.images.shape == (FRAMES, 32, 32, 3) and e.actions.shape == (FRAMES, 8)
        assert e.proprio.shape == (FRAMES, 8)  # joint_position (7) + gripper_position (1)
        assert list(e.gripper_command) == [-1.0] * CLOSE_AT + [1.0] * (FRAMES - CLOSE_AT)
        assert e.meta["task_text"] == f"put the cup in bowl {i}"
        # the frames come back in order: red level 20 t (video-coded, so within a few levels)
        red = e.images[:, :, :, 0].astype(float).mean(axis=(1, 2))
        assert np.all(np.diff(red) > 5) and abs(red[0] - 0) < 12


def test_sweet_import_lerobot_writes_a_recorded_dataset(openpi, tmp_path, capsys):
    out = tmp_path / "imported"
    assert main(["import", "lerobot", str(openpi), "--preset", "droid-openpi", "--out", str(out),
                 "--image-size", "32", "--max-episodes", "1"]) == 0
    episodes = read_episodes(out, "recorded")
    meta = read_sweet_meta(out)
    assert len(episodes) == 1 and meta["kind"] == "recorded" and meta["source_kind"] == "lerobot"
    assert meta["camera"] == "exterior_image_1_left" and meta["camera_matrix"] is None
    assert episodes[0].meta["task_text"] == "put the cup in bowl 0"
    assert not list(tmp_path.glob(".*partial*"))


def test_lerobot_missing_video_is_named_and_nothing_downloads(openpi, tmp_path):
    root = _copy(openpi, tmp_path)
    next((root / "videos" / "exterior_image_1_left").rglob("*.mp4")).unlink()
    with pytest.raises(InputError) as err:
        read_lerobot(root, PRESETS["droid-openpi"], 32)
    assert "exterior_image_1_left" in str(err.value) and "download" in str(err.value)
    assert err.value.field == "video"


def test_lerobot_key_the_configuration_names_but_the_dataset_lacks(openpi):
    with pytest.raises(InputError, match="observation.images.exterior_1_left.*exterior_image_1_left"):
        read_lerobot(openpi, PRESETS["droid-lerobot"], 32)  # lerobot's DROID port naming on openpi's files
    keys = PRESETS["droid-openpi"].with_overrides(gripper="gripper_width")
    with pytest.raises(InputError) as err:
        read_lerobot(openpi, keys, 32)
    assert err.value.field == "gripper_width"


@pytest.mark.parametrize("damage,match", [
    ("no_info", "info.json: missing"),
    ("v21", "v2.1.*convert_dataset_v21_to_v30"),
    ("no_data", "data/chunk-000/file-000.parquet: field .data.: missing"),
    ("not_a_dir", "no such directory"),
])
def test_lerobot_directory_damage(openpi, tmp_path, damage, match):
    root = _copy(openpi, tmp_path)
    info = root / "meta" / "info.json"
    if damage == "no_info":
        info.unlink()
    elif damage == "v21":
        info.write_text(json.dumps({**json.loads(info.read_text()), "codebase_version": "v2.1"}))
    elif damage == "no_data":
        (root / "data" / "chunk-000" / "file-000.parquet").unlink()
    else:
        root = tmp_path / "absent"
    with pytest.raises(InputError, match=match):
        read_lerobot(root, PRESETS["droid-openpi"], 32)


# --- MCAP ---------------------------------------------------------------------------------------------
def test_mcap_foxglove_protobuf_images_aligned_to_json_state(good_mcap):
    episode, stats = read_mcap_episode(good_mcap, TOPICS, 32)
    assert stats.frames == stats.kept == FRAMES and stats.dropped_no_state == {}
    assert episode.images.shape == (FRAMES, 32, 32, 3) and not episode.simulated
    assert list(episode.gripper_command) == [-1.0] * CLOSE_AT + [1.0] * (FRAMES - CLOSE_AT)
    np.testing.assert_allclose(episode.eef_pos[:, 0], 0.5 + 0.01 * np.arange(FRAMES))
    assert episode.meta["actions"].startswith("derived") and episode.actions.shape == (FRAMES, 4)
    assert abs(episode.meta["fps"] - 15.0) < 0.01


def test_frames_without_state_inside_the_tolerance_are_dropped_and_counted(tmp_path):
    path = make_mcap(tmp_path / "late_gripper.mcap", gripper_from=4)
    episode, stats = read_mcap_episode(path, TOPICS, 32)
    assert stats.kept == FRAMES - 4 and stats.dropped_no_state == {"gripper": 4}
    assert episode.meta["frames_dropped"] == {"gripper": 4}
    lagged = make_mcap(tmp_path / "lagged.mcap", state_lag_ns=200_000_000)
    with pytest.raises(InputError, match="0 of 12 camera frames.*pose: 12") as err:
        read_mcap_episode(lagged, TOPICS, 32)
    assert err.value.field == "/ee_pose"


def test_damaged_mcap_is_refused_whole_with_what_was_read(good_mcap, tmp_path):
    data = good_mcap.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"truncated.*\d+ messages read up to offset \d+.*refused") as err:
        read_mcap_episode(truncated, TOPICS, 32)
    assert int(str(err.value).split(" messages read")[0].rsplit(" ", 1)[1]) > 0  # what was read before the damage
    bad_magic = tmp_path / "bad_magic.mcap"
    bad_magic.write_bytes(b"JUNK" + data[4:])
    with pytest.raises(InputError, match="bad magic") as err:
        read_mcap_episode(bad_magic, TOPICS, 32)
    assert err.value.field == "magic"
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF  # inside a chunk: only CRC validation catches it
    crc = tmp_path / "crc.mcap"
    crc.write_bytes(bytes(flipped))
    with pytest.raises(InputError, match="failed CRC"):
        read_mcap_episode(crc, TOPICS, 32)


def test_absent_topic_and_undecodable_image(good_mcap, tmp_path):
    with pytest.raises(InputError, match="topic '/wrist' absent; the file has: /camera, /ee_pose, /gripper"):
        read_mcap_episode(good_mcap, replace(TOPICS, image="/wrist"), 32)
    broken = make_mcap(tmp_path / "broken_image.mcap", corrupt_frame=3)
    with pytest.raises(InputError, match=r"image at log time \d+ ns does not decode") as err:
        read_mcap_episode(broken, TOPICS, 32)
    assert err.value.field == "/camera" and "broken_image.mcap" in str(err.value)


def test_cli_import_mcap_folder_and_its_errors(good_mcap, tmp_path, capsys):
    folder = tmp_path / "logs"
    folder.mkdir()
    shutil.copy(good_mcap, folder / "a.mcap")
    shutil.copy(good_mcap, folder / "b.mcap")
    out = tmp_path / "imported"
    args = ["import", "mcap", str(folder), "--image-topic", "/camera", "--state-topic", "/ee_pose",
            "--gripper-topic", "/gripper", "--gripper-open", "0.04", "--gripper-closed", "0", "--image-size", "32"]
    assert main([*args, "--out", str(out), "--task", "lift", "--scene", "lab-1"]) == 0
    episodes = read_episodes(out, "lift")
    meta = read_sweet_meta(out)
    assert len(episodes) == 2 and meta["task"] == "lift" and meta["scenes"] == ["lab-1", "lab-1"]
    assert episodes[0].eef_pos is not None and meta["episode_facts"][0]["actions"].startswith("derived")
    # a damaged file in the folder: exit 2, the named error, and no output directory at all
    (folder / "c.mcap").write_bytes(good_mcap.read_bytes()[:-40])
    assert main([*args, "--out", str(tmp_path / "second")]) == 2
    assert "c.mcap" in capsys.readouterr().err
    assert not (tmp_path / "second").exists() and not list(tmp_path.glob(".*partial*"))


# --- sources and splits -------------------------------------------------------------------------------
def test_source_specs_are_validated_by_name():
    assert SourceSpec.from_config("lift", None).kind == "scripted"
    with pytest.raises(InputError, match="kind 'hdf5'"):
        SourceSpec.from_config("lift", {"kind": "hdf5", "path": "x"})
    with pytest.raises(InputError, match="needs a path"):
        SourceSpec.from_config("lift", {"kind": "mcap"})
    with pytest.raises(InputError, match=r"unknown key\(s\) \['image_key'\] for a mcap source"):
        SourceSpec.from_config("lift", {"kind": "mcap", "path": "x", "image_key": "y"})
    from resources.config import load_profile

    with pytest.raises(ValueError, match="episode_sources.lift.*needs a path"):
        load_profile("tiny", {"episode_sources": {"lift": {"kind": "robomimic"}}})
    with pytest.raises(ValueError, match="episode_sources.kitchen: not a task"):
        load_profile("tiny", {"episode_sources": {"kitchen": {"kind": "dataset", "path": "x"}}})


def test_splits_by_scene_and_held_out_tail(good_mcap):
    episode, _ = read_mcap_episode(good_mcap, TOPICS, 32)
    episodes = [replace(episode, meta={**episode.meta, "scene": s}) for s in ["a", "a", "b", "a", "b", "a"]]
    counts = assign_splits(episodes, heldout=1, unseen_scenes=("b",))
    assert counts == {"train": 3, "heldout": 1, "unseen": 2}
    assert [e.meta["split"] for e in episodes] == ["train", "train", "unseen", "train", "unseen", "heldout"]
    with pytest.raises(InputError, match="no training episodes"):
        assign_splits(episodes, heldout=4, unseen_scenes=("b",))


def test_ros2_and_json_encoded_logs(tmp_path):
    from recordings import make_json_image_mcap, make_ros2_mcap

    ros = make_ros2_mcap(tmp_path / "ros2.mcap")
    topics = McapTopics(image="/camera/compressed", pose="/ee_pose", gripper="/gripper", gripper_field="data")
    episode, stats = read_mcap_episode(ros, topics, 32)
    assert stats.kept == FRAMES and list(episode.gripper_command[CLOSE_AT - 1:CLOSE_AT + 1]) == [-1.0, 1.0]
    np.testing.assert_allclose(episode.eef_pos[:, 0], 0.4 + 0.01 * np.arange(FRAMES))
    from recordings import frame_image

    from sweet_pipeline.data.lerobot_source import square_resize

    # PNG is lossless: each stored frame is exactly its source frame, centre-cropped and resized
    assert all(np.array_equal(episode.images[t], square_resize(frame_image(t), 32)) for t in range(FRAMES))
    js = make_json_image_mcap(tmp_path / "json.mcap")
    episode, _ = read_mcap_episode(js, McapTopics(image="/camera", gripper="/gripper"), 32)
    assert len(episode) == 4 and episode.eef_pos is None and episode.actions.shape == (4, 4)


# --- the authors' release layout on a recorded dataset (no calibration: the file's own arrow points) -----
def _release_layout(tmp_path: Path, with_points: bool = True, step2_start: int = 6) -> tuple[Path, Path]:
    meta_dir = tmp_path / "meta"
    meta_dir.mkdir()
    prompts = []
    for ep in (0, 1):
        for step, (a, b) in enumerate([(0, 6), (step2_start, 11)], start=1):
            name = f"demo_{ep}_step{step}"
            prompts.append({"step_name": name, "task": "lift", "demo_name": f"demo_{ep}", "step_idx": step,
                            "prompt": f"step {step} of demo {ep}"})
            ends = {"A": {"frame_index": a}, "B": {"frame_index": b}}
            if with_points:
                ends["A"]["point"], ends["B"]["point"] = [8 * step, 10], [8 * step + 4, 20]
            (meta_dir / f"{name}.json").write_text(json.dumps({"video_id": f"demo_{ep}", "step_name": name, **ends}))
    (tmp_path / "prompts.json").write_text(json.dumps(prompts))
    return tmp_path / "prompts.json", meta_dir


def test_release_layout_with_arrow_points_on_a_recorded_dataset(openpi, tmp_path, capsys):
    from sweet_pipeline.keyframes.annotation_io import load_annotations

    dataset = tmp_path / "recorded"
    assert main(["import", "lerobot", str(openpi), "--preset", "droid-openpi", "--out", str(dataset),
                 "--image-size", "32"]) == 0
    prompts, meta_dir = _release_layout(tmp_path)
    out = tmp_path / "lift.json"
    args = ["annotations", "import-release", str(prompts), "--meta-dir", str(meta_dir), "--dataset", str(dataset),
            "--task", "lift", "--out", str(out)]
    assert main(args) == 0
    _, annotations = load_annotations(out, {0: FRAMES, 1: FRAMES})
    first = annotations[0].transitions
    assert [t.gripper_transition for t in first] == ["open->closed", "closed->closed"]  # from the gripper signal
    assert first[0].start_point == (8 / 32, 10 / 32) and first[1].end_point == (20 / 32, 20 / 32)
    assert first[1].text == "step 2 of demo 0"
    # no points and no calibration to project them: refused, naming what is missing
    bare = tmp_path / "bare"
    bare.mkdir()
    prompts, meta_dir = _release_layout(bare, with_points=False)
    assert main(["annotations", "import-release", str(prompts), "--meta-dir", str(meta_dir), "--dataset",
                 str(dataset), "--task", "lift", "--out", str(tmp_path / "x.json")]) == 2
    assert "no arrow end points" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    prompts, meta_dir = _release_layout(broken, step2_start=7)
    assert main(["annotations", "import-release", str(prompts), "--meta-dir", str(meta_dir), "--dataset",
                 str(dataset), "--task", "lift", "--out", str(tmp_path / "y.json")]) == 2
    assert "starts at 7, step 1 ends at 6" in capsys.readouterr().err


def test_a_gripper_range_of_zero_width_is_refused(good_mcap, tmp_path, capsys):
    args = ["import", "mcap", str(good_mcap), "--image-topic", "/camera", "--gripper-topic", "/gripper",
            "--gripper-open", "0.5", "--gripper-closed", "0.5", "--out", str(tmp_path / "x")]
    assert main(args) == 2
    assert "gripper_open and gripper_closed are both 0.5" in capsys.readouterr().err


def test_a_message_that_does_not_decode_is_named(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "garbled.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("object", "jsonschema", b"{}")
        gripper = writer.register_channel("/gripper", "json", schema)
        camera = writer.register_channel("/camera", "json", schema)
        writer.add_message(gripper, log_time=5, publish_time=5, data=b"{not json")
        writer.add_message(camera, log_time=6, publish_time=6, data=b"{}")
        writer.finish()
    with pytest.raises(InputError, match=r"garbled.mcap: field '/gripper': message at log time 5 ns does not decode"):
        read_mcap_episode(path, McapTopics(image="/camera", gripper="/gripper"), 32)
