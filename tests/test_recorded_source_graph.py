"""Recorded tasks in the graph. Can: MCAP logs imported with `sweet import mcap` (with a camera calibration)
flow through episodes, proposed keyframes, arrow frames, the planner (trained on every task), its edits and
the held-out metrics, where task-state metrics say unavailable. Lift: a LeRobot directory in openpi's DROID
naming (no pose, no calibration) imported with `sweet import lerobot`, annotated from the release layout
(arrow points in pixels), with one scene held out: Table 1 rows for the seen and the unseen scene."""

import json

import pytest
from dagster import DagsterInstance
from recordings import import_can_logs, make_openpi_dataset

from assets.definitions import build_definitions
from resources import ArtifactStore
from sweet_pipeline.cli import main
from sweet_pipeline.keyframes.annotation_io import load_annotations


@pytest.fixture(scope="module")
def recorded_can(tmp_path_factory):
    base = tmp_path_factory.mktemp("recorded")
    dataset = import_can_logs(base, logs=3, calibrated=True)
    lerobot = make_openpi_dataset(base / "droid_openpi", episodes=4, scenes=[0, 0, 0, 1])
    lift_dataset = base / "lift_dataset"
    assert main(["import", "lerobot", str(lerobot), "--preset", "droid-openpi", "--scene-key", "scene_id",
                 "--image-size", "64", "--out", str(lift_dataset)]) == 0
    annotations = base / "annotations"
    annotations.mkdir()
    prompts, meta_dir = _release_layout(base, episodes=4)
    assert main(["annotations", "import-release", str(prompts), "--meta-dir", str(meta_dir), "--dataset",
                 str(lift_dataset), "--task", "lift", "--arrow-image-size", "64",
                 "--out", str(annotations / "lift.json")]) == 0
    home = base / "home"
    defs = build_definitions("tiny", str(home), overrides={"annotations_dir": str(annotations), "episode_sources": {
        "can": {"kind": "dataset", "path": str(dataset), "heldout": 1},
        "lift": {"kind": "dataset", "path": str(lift_dataset), "heldout": 1, "unseen_scenes": ["1"]}}})
    instance = DagsterInstance.ephemeral()
    results = {}
    for task in ("lift", "square", "can"):
        results[f"data[{task}]"] = defs.resolve_job_def("sweet_main").execute_in_process(
            instance=instance, partition_key=task)
    results["planner"] = defs.resolve_job_def("sweet_planner").execute_in_process(instance=instance)
    for task in ("can", "lift"):
        results[f"edits[{task}]"] = defs.resolve_job_def("sweet_edits").execute_in_process(instance=instance,
                                                                                          partition_key=task)
    return ArtifactStore(root=str(home)), results


def _release_layout(base, episodes: int):
    """The authors' layout for Lift (grasp at frame 6, lift to 11), arrow points in 64 px pixels."""
    meta_dir = base / "release_meta"
    meta_dir.mkdir()
    prompts = []
    texts = ["Move down to grasp the red cube.", "Lift the grasped red cube upward."]
    for ep in range(episodes):
        for step, (a, b) in enumerate([(0, 6), (6, 11)], start=1):
            name = f"demo_{ep}_step{step}"
            prompts.append({"step_name": name, "task": "lift", "demo_name": f"demo_{ep}", "step_idx": step,
                            "prompt": texts[step - 1]})
            (meta_dir / f"{name}.json").write_text(json.dumps({
                "video_id": f"demo_{ep}", "step_name": name, "A": {"frame_index": a, "point": [20, 10 + 10 * step]},
                "B": {"frame_index": b, "point": [24, 20 + 10 * step]}}))
    (base / "prompts.json").write_text(json.dumps(prompts))
    return base / "prompts.json", meta_dir


def test_recorded_partition_flows_to_the_planner_and_its_metrics(recorded_can):
    store, results = recorded_can
    assert all(r.success for r in results.values()), [k for k, r in results.items() if not r.success]
    events = {e.asset_key.to_user_string(): e.materialization.metadata
              for e in results["data[can]"].get_asset_materialization_events()}
    episodes = events["raw_episodes"]
    assert episodes["source"].value == "dataset" and episodes["simulated"].value is False
    assert episodes["episodes"].value == 2 and episodes["heldout_episodes"].value == 1
    assert episodes["camera_calibrated"].value is True
    assert events["keyframe_annotations"]["source"].value == "proposer"
    assert events["task_state_probe"]["available"].value is False
    _, annotations = load_annotations(store.path("keyframe_annotations", "can") / "annotations.json")
    assert [t.gripper_transition for t in annotations[0].transitions] == ["open->closed", "closed->closed",
                                                                          "closed->open"]
    assert {"arrow" if t.cue == "arrow" else "circle" for a in annotations for t in a.transitions} <= {"arrow",
                                                                                                   "circle"}
    # the planner trained on the recorded task beside the simulated ones
    lora = store.manifest("planner_lora", None)
    assert lora["inputs"]["arrow_frames[can]"] == store.data_version("arrow_frames", "can")
    rows = json.loads((store.path("edited_targets", "can") / "metrics.json").read_text())
    assert rows and all("task_state_error" not in r and r["task_state"].startswith("unavailable") for r in rows)
    assert all(0 <= r["ssim"] <= 1 for r in rows)
    verdicts = json.loads((store.path("filtered_edits", "can") / "filter.json").read_text())
    assert verdicts["not_applicable"] and verdicts["edits"] == []
    control = json.loads((store.path("cue_controllability", "can") / "cue_control.json").read_text())
    assert control["available"] is False and "no task-state probe" in control["reason"]  # named, not estimated


def test_a_lerobot_partition_with_release_annotations_and_an_unseen_scene(recorded_can):
    store, results = recorded_can
    assert results["edits[lift]"].success
    events = {e.asset_key.to_user_string(): e.materialization.metadata
              for e in results["data[lift]"].get_asset_materialization_events()}
    assert events["raw_episodes"]["unseen_episodes"].value == 1 and events["raw_episodes"]["episodes"].value == 2
    assert events["keyframe_annotations"]["source"].value.endswith("lift.json")
    rows = json.loads((store.path("edited_targets", "lift") / "metrics.json").read_text())
    assert {r["split"] for r in rows} == {"heldout", "unseen"}
    assert {r["method"] for r in rows if r["split"] == "unseen"} >= {"identity", "nearest training keyframe"}
