"""The whole graph on the tiny profile: data stages for every task, planner (base + LoRA), edits, the
edit filter and mixed dataset, the three predictor variants and the closed-loop table (lift only)."""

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


def test_filter_and_mixed_dataset(pipeline):
    store, _ = pipeline
    verdict = json.loads((store.path("filtered_edits", "lift") / "filter.json").read_text())
    assert verdict["summary"]["edits"] == len(verdict["edits"]) > 0
    assert set(verdict["summary"]["failed"]) == {"background_distortion", "object_disappearance",
                                                 "robot_inconsistency", "wrong_task_state"}
    index = json.loads((store.path("mixed_dataset", "lift") / "mixed_dataset.json").read_text())
    kept = sum(e["passed"] for e in verdict["edits"])
    assert len(index["edited_goals"]) == kept
    assert index["chunks_per_variant"]["real"] > 0


def test_predictor_variants_and_closed_loop_table(pipeline):
    from sweet_pipeline.predictor.modeling_goal_diffusion import GoalPolicy

    store, instance = pipeline
    for variant in ("real", "gen", "mix"):
        manifest = store.manifest("trained_predictor", f"lift|{variant}")
        assert manifest["inputs"]["mixed_dataset[lift]"] == store.data_version("mixed_dataset", "lift")
    GoalPolicy.from_pretrained(store.path("trained_predictor", "lift|mix"))
    eval_dir = store.path("closed_loop_eval", "lift")
    table = json.loads((eval_dir / "success_rates.json").read_text())
    cells = {(r["variant"], r["target"], r["mode"]) for r in table}
    assert cells == {(v, t, "one-shot") for v in ("real", "gen", "mix") for t in ("generated", "real")} | {
        ("mix", "generated", "feedback")}
    assert all(r["trials"] == 1 and 0 <= r["success_rate"] <= 1 for r in table)
    trials = json.loads((eval_dir / "trials.json").read_text())
    videos = [eval_dir / t["video"] for t in trials if t.get("video")]
    assert videos and all(v.stat().st_size > 0 for v in videos)
    manifest = store.manifest("closed_loop_eval", "lift")
    assert manifest["inputs"]["trained_predictor[lift|mix]"] == store.data_version("trained_predictor", "lift|mix")
    # the profile runs the predictor stage on lift only
    assert not store.path("trained_predictor", "can|mix").exists()
