"""The whole graph on the tiny profile: data stages for every task, planner (base + LoRA), edits."""

import json

import pytest
from dagster import DagsterInstance
from safetensors.numpy import load_file

from assets.definitions import build_definitions
from assets.main import run_pipeline
from resources import ArtifactStore


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    home = tmp_path_factory.mktemp("sweet_home")
    instance = DagsterInstance.ephemeral()
    assert run_pipeline(build_definitions("tiny", str(home)), instance, ["lift", "can", "square"])
    return ArtifactStore(root=str(home)), instance


def test_planner_artifacts_and_lineage(pipeline):
    store, _ = pipeline
    lora = store.manifest("planner_lora", None)
    assert lora["inputs"]["planner_base"] == store.data_version("planner_base", None)
    assert set(lora["inputs"]) >= {"arrow_frames[lift]", "arrow_frames[can]", "arrow_frames[square]"}
    assert (store.path("planner_lora", None) / "kontext_tiny_lora.safetensors").exists()
    assert store.manifest("edited_targets", "can")["inputs"]["planner_lora"] == lora["data_version"]


@pytest.mark.parametrize("task,horizon", [("lift", 2), ("can", 3), ("square", 3)])
def test_edited_targets_hold_edits_plans_and_heldout_metrics(pipeline, task, horizon):
    store, _ = pipeline
    path = store.path("edited_targets", task)
    arrays = load_file(str(path / "edits.safetensors"))
    records = json.loads((path / "edits.json").read_text())
    n = len(records["single_step"])
    assert arrays["single_step_with_arrow"].shape[0] == arrays["single_step_language_only"].shape[0] == n
    assert arrays["plans"].shape[:2] == (len(records["plans"]), horizon + 1)
    assert all(r["lora_data_version"] == store.data_version("planner_lora", None) for r in records["single_step"])
    rows = json.loads((path / "metrics.json").read_text())
    methods = {r["method"] for r in rows}
    assert methods == {"kontext-tiny+arrow", "kontext-tiny (language only)", "identity", "nearest training keyframe"}
    for r in rows:
        assert r["n"] == horizon and r["split"] == "heldout"  # one held-out episode in the tiny profile
        assert r["lpips"] is None and r["lpips_unavailable"]
        assert 0 <= r["ssim"] <= 1 and r["task_state_error"] >= 0
