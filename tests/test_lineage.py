"""Finding a report row by its field path (the lineage chain itself is tested on the tiny graph)."""

import pytest

from sweet_pipeline.errors import InputError
from sweet_pipeline.lineage import find_row, split_key

REPORT = {"keyframe_metrics": [
    {"dataset": "robomimic-can", "method": "wan2.2-ti2v+arrow", "source": "video_baseline[can]"},
    {"dataset": "robomimic-can", "method": "flux-kontext+arrow", "source": "video_baseline[can]"},
    {"dataset": "robomimic-lift", "method": "wan2.2-ti2v+arrow", "source": "video_baseline[lift]"}],
    "success_rates": [
    {"task": "lift", "variant": "mix", "target": "generated", "mode": "one-shot", "source": "closed_loop_eval[lift]"},
    {"task": "lift", "variant": "mix", "target": "generated", "mode": "feedback", "source": "closed_loop_eval[lift]"},
    {"task": "lift", "variant": "mix", "target": "generated", "mode": "one-shot", "cues": "scene",
     "source": "closed_loop_eval[lift]"},
    {"task": "lift", "variant": "real", "target": "generated", "mode": "one-shot", "source": "closed_loop_eval[lift]"}]}


def test_values_with_dots_and_suffixes_are_matched():
    assert find_row(REPORT, "keyframe_metrics.can.wan2.2-ti2v+arrow", "r.json")["dataset"] == "robomimic-can"
    assert find_row(REPORT, "keyframe_metrics.lift.wan2.2-ti2v+arrow", "r.json")["source"] == "video_baseline[lift]"


def test_one_shot_is_the_default_mode_and_ambiguity_is_named():
    assert find_row(REPORT, "success_rates.lift.mix.generated", "r.json")["mode"] == "one-shot"
    assert "cues" not in find_row(REPORT, "success_rates.lift.mix.generated", "r.json")  # the expert-cue row
    assert find_row(REPORT, "success_rates.lift.mix.generated.scene", "r.json")["cues"] == "scene"
    assert find_row(REPORT, "success_rates.lift.mix.generated.feedback", "r.json")["mode"] == "feedback"
    with pytest.raises(InputError, match="rows match"):
        find_row(REPORT, "success_rates.lift.generated", "r.json")
    with pytest.raises(InputError, match="no section"):
        find_row(REPORT, "tables.lift", "r.json")


def test_keys_split_into_asset_and_partition():
    assert split_key("trained_predictor[lift|mix]") == ("trained_predictor", "lift|mix")
    assert split_key("planner_lora") == ("planner_lora", None)
