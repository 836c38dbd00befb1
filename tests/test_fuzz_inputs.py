"""Property-based fuzzing (hypothesis) of the readers a user's files reach and of the CLI parser:
whatever the input, only the project's own InputError (or argparse's exit) comes out, and nothing
is written on failure."""

import json
import string

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sweet_pipeline.cli import build_parser
from sweet_pipeline.cli import main as sweet
from sweet_pipeline.errors import InputError
from sweet_pipeline.keyframes.annotation_io import SCHEMA_ID, load_annotations, load_release_annotations

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# no subnormal floats: a native library loaded earlier in the same test process can switch the CPU to
# flush-to-zero, and hypothesis then refuses to draw them (FloatingPointError); the readers' bounds checks
# do not depend on them
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 300) | st.floats(allow_nan=True, allow_subnormal=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=20)
transition = st.fixed_dictionaries({}, optional={
    "start": json_values | st.integers(-2, 60), "end": json_values | st.integers(-2, 60),
    "start_frame": st.integers(-2, 60), "end_frame": st.integers(-2, 60),
    "prompt": json_values | st.text(max_size=10), "text": st.text(max_size=10),
    "step": json_values, "gripper_transition": st.sampled_from(["open->closed", "closed->open", "x"]) | json_values,
    "cue": st.sampled_from(["arrow", "circle"]) | json_values,
    "start_point": json_values,
    "end_point": st.lists(st.floats(0, 1, allow_subnormal=False), min_size=2, max_size=2) | json_values})
records = st.lists(transition | json_values | st.builds(lambda t, k: {**t, k: 1}, transition, st.text(max_size=5)),
                   min_size=1, max_size=3)
episode_names = st.sampled_from(["demo_0", "demo_1", "0", "1", "1.0", "demo_x", "episode_2", ""]) | st.text(max_size=6)
release_payloads = (st.dictionaries(episode_names, records | json_values, max_size=3)
                    | st.lists(st.fixed_dictionaries({"episode": episode_names | st.integers(-1, 3),
                                                      "transitions": records}) | json_values, max_size=3)
                    | json_values)
schema_payloads = st.fixed_dictionaries(
    {"schema": st.just(SCHEMA_ID) | json_values, "task": st.just("lift") | json_values,
     "episodes": st.lists(st.fixed_dictionaries({}, optional={
         "episode_index": st.integers(-1, 3) | json_values, "num_frames": st.integers(-1, 80) | json_values,
         "seed": json_values, "transitions": records | json_values}) | json_values, max_size=3)
     | json_values})


def _only_input_errors(reader, path, *args):
    try:
        reader(path, *args)
    except InputError as exc:
        assert str(path) in str(exc)


@FUZZ
@given(payload=release_payloads)
def test_release_reader_raises_only_input_errors(tmp_path, payload):
    path = tmp_path / "release.json"
    path.write_text(json.dumps(payload))
    _only_input_errors(load_release_annotations, path, {0: 50, 1: 50, 2: 50})


@FUZZ
@given(payload=schema_payloads)
def test_schema_reader_raises_only_input_errors(tmp_path, payload):
    path = tmp_path / "annotations.json"
    path.write_text(json.dumps(payload))
    _only_input_errors(load_annotations, path, {0: 50, 1: 50})


@FUZZ
@given(data=st.binary(max_size=200))
def test_readers_on_arbitrary_bytes(tmp_path, data):
    path = tmp_path / "file.json"
    path.write_bytes(data)
    _only_input_errors(load_release_annotations, path)
    _only_input_errors(load_annotations, path)


OPTIONS = ["--task", "--out", "--image-size", "--max-demos", "--seed", "--steps", "--arrow", "--text",
           "--retrieval-strength", "--threads", "--sampler-steps", "--expert-noise", "--variant", "--mode",
           "--target", "--cues", "--device", "--image", "--planner", "--dataset"]
tokens = st.sampled_from(OPTIONS) | st.sampled_from(["lift", "can", "-1", "0", "1e9", "nan", "inf", "3", "0.5",
                                                     "1,2,3,4", "x"]) | st.text(string.printable, max_size=6)


@FUZZ
@given(verb=st.sampled_from([["import", "robomimic"], ["annotations", "import-release"], ["plan"], ["rollout"]]),
       argv=st.lists(tokens, max_size=8))
def test_the_parser_refuses_or_accepts_but_never_crashes(verb, argv):
    try:
        build_parser().parse_args([*verb, *argv])
    except SystemExit as exc:
        assert exc.code == 2


@FUZZ
@given(data=st.binary(max_size=300))
def test_robomimic_import_of_arbitrary_bytes_exits_2_and_writes_nothing(tmp_path, data, capsys):
    source, out = tmp_path / "file.hdf5", tmp_path / "out"
    source.write_bytes(data)
    assert sweet(["import", "robomimic", str(source), "--task", "lift", "--out", str(out)]) == 2
    assert str(source) in capsys.readouterr().err
    assert not out.exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir())


@pytest.mark.parametrize("payload", [{"schema": SCHEMA_ID, "task": "lift", "episodes": [
    {"episode_index": 0, "num_frames": 5, "transitions": "abc"}]}])
def test_a_string_where_transitions_belong_is_named(tmp_path, payload):
    path = tmp_path / "a.json"
    path.write_text(json.dumps(payload))
    with pytest.raises(InputError, match="episode 0"):
        load_annotations(path)
