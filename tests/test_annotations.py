import json

import numpy as np
import pytest

from sweet_pipeline.keyframes.annotate import annotate_from_phases, keyframes_from_phases
from sweet_pipeline.keyframes.annotation_io import (
    AnnotationError,
    load_annotations,
    load_release_annotations,
    save_annotations,
)
from sweet_pipeline.tasks import get_task_spec


@pytest.fixture(scope="module")
def annotations(lift_episodes, lift_sim):
    spec = get_task_spec("lift")
    return [annotate_from_phases(spec, e, i, lift_sim.camera_matrix(), 64) for i, e in enumerate(lift_episodes)]


def test_phase_keyframes_are_grasp_and_lift(annotations, lift_episodes):
    spec = get_task_spec("lift")
    for ann, ep in zip(annotations, lift_episodes):
        k = ann.keyframe_indices
        assert k[0] == 0 and k[0] < k[1] < k[2] < len(ep)
        assert ep.phases[k[1]] == spec.phase_index("grasp") and ep.phases[k[1] + 1] == spec.phase_index("lift")
        first, second = ann.transitions
        assert (first.gripper_transition, second.gripper_transition) == ("open->closed", "closed->closed")
        assert first.prompt == "Lift the red cube. Step1: Move down to grasp the red cube."
        # the lift moves the gripper up in the image (y decreases) by a visible amount
        assert second.cue == "arrow" and second.start_point[1] - second.end_point[1] > 0.05


def test_circle_for_in_place_release():
    from sweet_pipeline.keyframes.annotate import build_transitions

    spec = get_task_spec("can")

    class Ep:
        gripper_command = np.array([-1.0, 1.0, 1.0, -1.0])

    points = np.array([[0.5, 0.2], [0.5, 0.6], [0.8, 0.5], [0.801, 0.502]])
    trs = build_transitions(spec, Ep(), [0, 1, 2, 3], points)
    assert [t.cue for t in trs] == ["arrow", "arrow", "circle"]
    assert [t.gripper_transition for t in trs] == ["open->closed", "closed->closed", "closed->open"]


def test_missing_phase_names_the_field():
    from sweet_pipeline.data.schema import EpisodeFormatError

    with pytest.raises(EpisodeFormatError, match="episode 7: field 'phase'"):
        keyframes_from_phases(get_task_spec("lift"), np.zeros(10, dtype=int), "demo.h5", 7)


def test_schema_round_trip_and_validation(tmp_path, annotations):
    path = tmp_path / "lift.json"
    save_annotations(path, "lift", annotations)
    task, back = load_annotations(path, {a.episode_index: a.num_frames for a in annotations})
    assert task == "lift" and [a.to_json() for a in back] == [a.to_json() for a in annotations]

    payload = json.loads(path.read_text())
    tr = payload["episodes"][1]["transitions"]
    tr[1]["start_frame"] = tr[0]["start_frame"]  # overlaps the previous transition
    path.write_text(json.dumps(payload))
    with pytest.raises(AnnotationError, match=r"lift.json: episode 1: field 'transitions\[1\].start_frame'.*monotonic"):
        load_annotations(path)

    payload = json.loads((tmp_path / "lift.json").read_text())
    payload["episodes"][0]["transitions"][1]["end_frame"] = 10_000
    path.write_text(json.dumps(payload))
    with pytest.raises(AnnotationError, match=r"episode 0: field 'transitions\[1\].end_frame': index 10000 outside"):
        load_annotations(path)

    payload["episodes"][0]["transitions"][1]["end_frame"] = payload["episodes"][0]["transitions"][1]["start_frame"] + 1
    payload["episodes"][0]["transitions"][0]["text"] = "  "
    path.write_text(json.dumps(payload))
    with pytest.raises(AnnotationError, match=r"transitions\[0\].text': empty text"):
        load_annotations(path)


def test_release_format_accepts_its_spellings_and_validates(tmp_path):
    path = tmp_path / "release.json"
    path.write_text(json.dumps({
        "demo_0": [{"start_idx": 0, "end_idx": 30, "prompt": "grasp"}, {"start": 30, "end": 50, "text": "lift"}],
        "demo_3": [{"start_frame": 0, "end_frame": 20, "instruction": "grasp"}],
    }))
    spans = load_release_annotations(path, {0: 60, 3: 40})
    assert spans == {0: [(0, 30, "grasp"), (30, 50, "lift")], 3: [(0, 20, "grasp")]}
    with pytest.raises(AnnotationError, match="demo_0: field 'transitions\\[1\\].end_frame': index 50 outside"):
        load_release_annotations(path, {0: 45, 3: 40})
    path.write_text(json.dumps({"demo_1": [{"start": 0, "prompt": "x"}]}))
    with pytest.raises(AnnotationError, match="demo_1: field 'transitions\\[0\\].end_frame': missing"):
        load_release_annotations(path)
