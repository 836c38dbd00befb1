"""Bad inputs to the CLI, one per class the reliability review found: each is refused with exit code 2
and a one-line message naming the file (and episode and field where there is one), no traceback,
nothing partial left behind, and an existing output untouched."""

import json
import shutil
import struct
import sys
import zlib

import cv2
import h5py
import numpy as np
import pytest
from test_robomimic import write_robomimic

from sweet_pipeline.cli import main as sweet


def refused(capsys, argv, *names):
    """Run the CLI; it must exit 2 with one 'error:' line naming every string in ``names``."""
    try:
        code = sweet([str(a) for a in argv])
    except SystemExit as exc:  # argparse refuses out-of-range options itself
        code = exc.code
    err = capsys.readouterr().err
    sys.__stdout__.write(f"refused {argv[:2]}: {err.strip().splitlines()[-1][:300]}\n")  # pytest -s: what a user reads
    assert code == 2, err
    assert "Traceback" not in err, err
    for name in names:
        assert str(name) in err, f"{name!r} not named in: {err}"
    return err


@pytest.fixture(scope="module")
def rm_lift(tmp_path_factory, lift_sim, lift_episodes):
    path = tmp_path_factory.mktemp("bad") / "lift.hdf5"
    write_robomimic(path, lift_sim, lift_episodes)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, rm_lift):
    out = tmp_path_factory.mktemp("ds") / "lift"
    assert sweet(["import", "robomimic", str(rm_lift), "--task", "lift", "--out", str(out), "--image-size", "64"]) == 0
    return out


def _no_leftovers(directory):
    return [p.name for p in directory.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("kind", ["empty", "text", "truncated", "directory", "wrong_task", "bad_xml"])
def test_robomimic_files_that_cannot_be_imported_are_named(kind, tmp_path, rm_lift, lift_sim, lift_episodes,
                                                           capsys):
    bad = tmp_path / f"{kind}.hdf5"
    task = "lift"
    if kind == "empty":
        bad.write_bytes(b"")
    elif kind == "text":
        bad.write_text("demo_0,1,2,3\n")
    elif kind == "truncated":
        data = rm_lift.read_bytes()
        bad.write_bytes(data[: len(data) // 3])
    elif kind == "directory":
        bad.mkdir()
    elif kind == "wrong_task":
        shutil.copy(rm_lift, bad)
        task = "can"
    elif kind == "bad_xml":
        write_robomimic(bad, lift_sim, lift_episodes[:1])
        with h5py.File(bad, "a") as f:
            f["data/demo_0"].attrs["model_file"] = "<mujoco><worldbody><body></mujoco"
    out = tmp_path / "out"
    named = [bad] + (["demo_0", "model_file"] if kind == "bad_xml" else [])
    refused(capsys, ["import", "robomimic", bad, "--task", task, "--out", out, "--image-size", "32"], *named)
    assert not out.exists() and _no_leftovers(tmp_path) == []


@pytest.mark.parametrize("option", [["--max-demos", "-1"], ["--image-size", "0"], ["--image-size", "100000"]])
def test_robomimic_options_out_of_range_are_refused_before_any_work(option, tmp_path, rm_lift, capsys):
    out = tmp_path / "out"
    refused(capsys, ["import", "robomimic", rm_lift, "--task", "lift", "--out", out, *option], option[0])
    assert not out.exists()


def _release(path, payload):
    path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    return path


GOOD = [{"start": 0, "end": 20, "prompt": "grasp the cube"}, {"start": 20, "end": 40, "prompt": "lift the cube"}]


@pytest.mark.parametrize("case, payload, named", [
    ("gap", {"demo_0": [GOOD[0], {"start": 25, "end": 40, "prompt": "lift"}]}, "transitions[1].start_frame"),
    ("float id", {"1.0": GOOD}, "episode 1.0"),
    ("same episode twice", [{"episode": 0, "transitions": GOOD}, {"episode": "demo_0", "transitions": GOOD}],
     "annotated twice"),
    ("duplicate json key", f'{{"demo_0": {json.dumps(GOOD)}, "demo_0": {json.dumps(GOOD)}}}', "twice"),
    ("one transition for a two-subtask task", {"demo_0": GOOD[:1]}, "2 subtasks"),
    ("episode not in the dataset", {"demo_7": GOOD}, "episode 7"),
])
def test_release_annotations_are_refused_not_rewritten(case, payload, named, tmp_path, dataset, capsys):
    out = tmp_path / "annotations.json"
    out.write_text("previous good file")
    path = _release(tmp_path / "release.json", payload)
    refused(capsys, ["annotations", "import-release", path, "--dataset", dataset, "--task", "lift", "--out", out],
            path, named)
    assert out.read_text() == "previous good file", f"{case}: the existing output was touched"
    assert [p.name for p in tmp_path.iterdir() if ".tmp-" in p.name] == []


def test_release_annotations_of_another_task_and_into_a_directory(tmp_path, dataset, capsys):
    path = _release(tmp_path / "release.json", {"demo_0": GOOD})
    refused(capsys, ["annotations", "import-release", path, "--dataset", dataset, "--task", "can",
                     "--out", tmp_path / "a.json"], dataset, "'lift'")
    refused(capsys, ["annotations", "import-release", path, "--dataset", dataset, "--task", "lift",
                     "--out", tmp_path], tmp_path, "directory")
    assert [p.name for p in tmp_path.iterdir() if ".tmp-" in p.name] == []


def test_replacing_an_annotation_file_says_so(tmp_path, dataset, capsys):
    out = tmp_path / "a.json"
    args = ["annotations", "import-release", None, "--dataset", str(dataset), "--task", "lift", "--out", str(out)]
    args[2] = str(_release(tmp_path / "two.json", {"demo_0": GOOD, "demo_1": GOOD}))
    assert sweet(args) == 0
    assert "replaced" not in capsys.readouterr().err
    args[2] = str(_release(tmp_path / "one.json", {"demo_0": GOOD}))
    assert sweet(args) == 0
    err = capsys.readouterr().err
    assert "replaced" in err and "2 annotated episodes before" in err


def _png_claiming(path, width, height):
    """A valid PNG signature + IHDR claiming width x height (correct CRC), no pixel data worth decoding."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk + b"\x00\x00\x00\x00IEND\xaeB`\x82")
    return path


@pytest.mark.parametrize("case", ["huge header", "not square", "arrow outside", "arrow inf", "arrow 3 numbers",
                                  "text file", "missing", "empty text", "too many arrows", "gripper without arrow"])
def test_plan_checks_its_inputs_before_decoding_or_loading_a_model(case, tmp_path, capsys):
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.zeros((64, 64, 3), np.uint8))
    arrows, named = [], [image]
    if case == "huge header":
        _png_claiming(image, 65535, 65535)
    elif case == "not square":
        cv2.imwrite(str(image), np.zeros((64, 48, 3), np.uint8))
        named.append("square")
    elif case.startswith("arrow"):
        arrows = ["--arrow", {"arrow outside": "10,10,90,20", "arrow inf": "10,10,inf,20",
                              "arrow 3 numbers": "10,10,20"}[case]]
        named = ["--arrow"]
    elif case == "text file":
        image.write_text("not an image")
    elif case == "empty text":
        arrows, named = ["--text", "grasp the cube", "--text", " "], ["--text"]
    elif case == "too many arrows":
        arrows, named = ["--arrow", "1,1,2,2"] * 3, ["2 keyframes", "3 arrows"]
    elif case == "gripper without arrow":
        arrows, named = ["--arrow", "1,1,20,20", "--gripper", "open", "--gripper", "closed"], ["--gripper", "2 gripper"]
    elif case == "missing":
        image = tmp_path / "absent.png"
        named = [image]
    # the planner directory does not exist: every one of these must be refused before it is looked at
    refused(capsys, ["plan", "--image", image, "--task", "lift", *arrows, "--out", tmp_path / "plan.png",
                     "--planner", tmp_path / "no-planner"], *named)
    assert not (tmp_path / "plan.png").exists()


def test_broken_model_folders_are_named(tmp_path, capsys):
    from sweet_pipeline.planner.kontext_tiny import KontextTiny, KontextTinyConfig
    from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import save_base

    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.zeros((32, 32, 3), np.uint8))
    base = tmp_path / "base"
    base.mkdir()
    save_base(KontextTiny(KontextTinyConfig(image_size=32, patch_size=8, num_layers=1, num_single_layers=1)), base)
    (base / "backend.json").write_text(json.dumps({"backend": "kontext-tiny"}))
    config = json.loads((base / "config.json").read_text())
    (base / "config.json").write_text(json.dumps({**config, "no_such_field": 1}))
    plan = ["plan", "--image", image, "--task", "lift", "--out", tmp_path / "p.png", "--planner", base,
            "--lora", tmp_path / "none"]
    refused(capsys, plan, base, "no_such_field")
    (base / "config.json").write_text(json.dumps(config))
    (base / "kontext_tiny.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage")
    refused(capsys, plan, base)

    predictor = tmp_path / "predictor"
    predictor.mkdir()
    (predictor / "config.json").write_text('{"type": "diffusion", ')
    rollout = ["rollout", "--task", "lift", "--seed", "900000", "--predictor", predictor, "--target", "real"]
    refused(capsys, rollout, predictor)


def test_a_predictor_settings_file_without_down_dims_names_file_and_field(tmp_path, capsys):
    """The review's case: 'error: 'down_dims'' named neither the file nor the field."""
    from sweet_pipeline.predictor.configuration_goal_diffusion import PredictorSettings
    from sweet_pipeline.predictor.modeling_goal_diffusion import SETTINGS_FILE

    predictor = tmp_path / "predictor"
    predictor.mkdir()
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        (predictor / name).write_text("{}")
    settings = PredictorSettings().to_json()
    del settings["down_dims"]
    (predictor / SETTINGS_FILE).write_text(json.dumps({"settings": settings}))
    refused(capsys, ["rollout", "--task", "lift", "--seed", "900000", "--predictor", predictor, "--target", "real"],
            predictor / SETTINGS_FILE, "settings.down_dims")


@pytest.mark.parametrize("option", [["--threads", "0"], ["--seed", "-3"], ["--expert-noise", "nan"],
                                    ["--retrieval-strength", "2"]])
def test_rollout_options_out_of_range(option, capsys):
    argv = ["rollout", "--task", "lift", "--seed", "900000", *option]
    if option[0] == "--seed":
        argv = ["rollout", "--task", "lift", *option]
    refused(capsys, argv, option[0])
