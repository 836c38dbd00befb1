"""The whole graph again on the GPU backends (flux-kontext, wan2.2-ti2v), built from tiny random local
components and run on the CPU, over this module's copy of the tiny graph (conftest.py's `pipeline`)."""

import json
from pathlib import Path

import pytest
from tiny_pipeline import stale_after

from assets.definitions import build_definitions
from assets.main import run_pipeline


@pytest.fixture(scope="module")
def gpu_backends_pipeline(pipeline, tmp_path_factory):
    """The same store and instance, the planner switched to flux-kontext and the video baseline to
    wan2.2-ti2v: the data stages stay fresh (the backends are no setting of theirs), every stage from the
    planner to the report is rebuilt on the new backends. Without rollout videos: the default backends' run
    has them, and they are a third of a tiny evaluation's time (the b0 partitions render every frame of a
    trial for its MP4: 14 / 12 / 27 s against 6 / 5 / 7 s for b1)."""
    from tiny_components import save_tiny_flux_kontext, save_tiny_wan_ti2v

    store, instance = pipeline
    weights = tmp_path_factory.mktemp("weights")
    overrides = {
        "planner_backend": "flux-kontext", "planner_retrieval_strength": 0.0,
        "planner_cue_retrieval_px": 0.0, "planner_keep_gripper_px": 0.0, "planner_retrieval_fraction": 0.0,
        "planner_lora_options": {},
        "planner_options": {"model_path": str(save_tiny_flux_kontext(weights / "flux")), "dtype": "float32",
                            "max_sequence_length": 32},
        "video_backend": "wan2.2-ti2v", "video_clip_frames": 5, "eval_videos": 0,
        "video_options": {"model_path": str(save_tiny_wan_ti2v(weights / "wan")), "dtype": "float32",
                          "max_sequence_length": 16, "guidance_scale": 1.0},
    }
    defs = build_definitions("tiny", store.root, overrides=overrides)
    assert stale_after(pipeline, overrides) >= {"planner_base", "planner_lora", "video_baseline_model"}
    data_versions = {t: store.data_version("raw_episodes", t) for t in ("lift", "can", "square")}
    assert run_pipeline(defs, instance, ["lift", "can", "square"])
    assert {t: store.data_version("raw_episodes", t) for t in ("lift", "can", "square")} == data_versions
    return store


def test_gpu_backends_run_through_the_whole_graph(gpu_backends_pipeline):
    store = gpu_backends_pipeline
    assert json.loads((store.path("planner_base", None) / "backend.json").read_text())["backend"] == "flux-kontext"
    assert (store.path("planner_lora", None) / "sweet_planner_lora.safetensors").exists()
    assert json.loads((store.path("video_baseline_model", None) / "backend.json").read_text())["backend"] == \
        "wan2.2-ti2v"
    records = json.loads((store.path("edited_targets", "lift") / "edits.json").read_text())["single_step"]
    assert {r["backend"] for r in records} == {"flux-kontext"}
    manifest = store.manifest("closed_loop_eval", "lift|mix@b0")
    assert manifest["inputs"]["planner_lora"] == store.data_version("planner_lora", None)
    report = json.loads((Path(store.root) / "reports" / "latest" / "report.json").read_text())
    methods = {r["method"] for r in report["keyframe_metrics"]}
    assert {"flux-kontext+arrow", "flux-kontext (language only)", "wan2.2-ti2v+arrow", "identity",
            "nearest training keyframe"} <= methods
    assert not any("kontext-tiny" in m or "wan-tiny" in m for m in methods)
    assert {r["method"] for r in report["latency"]} == {"flux-kontext", "wan2.2-ti2v"}
    cost = " ".join(r["what"] for r in report["cost"])
    assert "flux-kontext LoRA training" in cost and "wan2.2-ti2v training" in cost


