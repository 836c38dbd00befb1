"""The asset graph on the tiny profile, materialised in process (Dagster's `materialize`)."""

import numpy as np
import pytest
from dagster import AssetKey, DagsterInstance

from assets.definitions import ALL_ASSETS, build_definitions
from assets.stale import rebuild, stale_partitions
from resources import ArtifactStore
from resources.artifacts import DATASET_DIR
from sweet_pipeline.data.lerobot_io import read_episodes
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.keyframes.triplets import load_triplets


@pytest.fixture(scope="module")
def materialised(tmp_path_factory):
    home = tmp_path_factory.mktemp("sweet_home")
    instance = DagsterInstance.ephemeral()
    defs = build_definitions("tiny", str(home))
    result = defs.resolve_job_def("sweet_main").execute_in_process(instance=instance, partition_key="lift")
    assert result.success
    return home, instance, result


def test_graph_materialises_with_checks_metadata_and_versions(materialised):
    home, instance, result = materialised
    checks = {c.check_name: c.passed for c in result.get_asset_check_evaluations()}
    # Lift's counterfactual frames all show the gripper state their label says (0 of 16 did not, docs/BENCHMARKS.md)
    assert checks == {"episode_integrity": True, "annotation_integrity": True,
                      "counterfactual_frames_show_their_label": True}
    events = {e.asset_key.to_user_string(): e.materialization for e in result.get_asset_materialization_events()}
    assert set(events) == {"raw_episodes", "keyframe_annotations", "arrow_frames", "task_state_probe",
                           "counterfactual_exemplars"}
    meta = events["raw_episodes"].metadata
    assert meta["episodes"].value == 4 and meta["heldout_episodes"].value == 1 and meta["unseen_episodes"].value == 1
    assert meta["unseen_scene"].value == "unseen-tinted"
    assert 0 < meta["expert_success_rate"].value <= 1
    assert "preview" in meta and meta["episodes_per_minute"].value > 0
    # the collection's journal is gone once its episodes are committed
    assert meta["attempts_from_journal"].value == 0
    assert not list((home / "artifacts" / "raw_episodes").glob(".lift.journal-*"))
    store = ArtifactStore(root=str(home))
    for name, event in events.items():
        manifest = store.manifest(name, "lift")
        assert event.tags["dagster/data_version"] == manifest["data_version"]
    # lineage: each artifact records the data versions of its inputs
    assert store.manifest("arrow_frames", "lift")["inputs"] == {
        "raw_episodes": store.data_version("raw_episodes", "lift"),
        "keyframe_annotations": store.data_version("keyframe_annotations", "lift"),
    }
    _, annotations = load_annotations(store.path("keyframe_annotations", "lift") / "annotations.json")
    arrays, infos = load_triplets(store.path("arrow_frames", "lift"))
    assert len(infos) == 2 * len(annotations) == arrays["arrow_frames"].shape[0]
    assert arrays["arrow_frames"].shape[1:] == (64, 64, 3)
    assert (arrays["arrow_frames"] != arrays["source_frames"]).any()
    assert [i.split for i in infos].count("heldout") == 2  # the held-out episode's two transitions


def test_code_version_change_marks_only_it_and_downstream_stale(materialised):
    home, instance, _ = materialised
    defs = build_definitions("tiny", str(home))
    assert stale_partitions(defs, instance) == []
    annotations = next(a for a in ALL_ASSETS if a.key == AssetKey("keyframe_annotations"))
    changed = annotations.map_asset_specs(lambda s: s.replace_attributes(code_version="annotations-changed"))
    defs2 = build_definitions("tiny", str(home), assets=[changed if a is annotations else a for a in ALL_ASSETS])
    stale = {(k.to_user_string(), p): causes for k, p, causes in stale_partitions(defs2, instance)}
    # task_state_probe trains on the counterfactual exemplars too, which re-simulate the annotated transitions
    assert set(stale) == {("keyframe_annotations", "lift"), ("arrow_frames", "lift"),
                          ("counterfactual_exemplars", "lift"), ("task_state_probe", "lift")}
    assert any("code version" in c for c in stale[("keyframe_annotations", "lift")])

    # rebuilding exactly those leaves nothing stale and does not re-run the episodes
    episodes_before = instance.get_latest_materialization_event(AssetKey("raw_episodes")).run_id
    assert rebuild(defs2, instance, stale_partitions(defs2, instance))
    assert stale_partitions(defs2, instance) == []
    assert instance.get_latest_materialization_event(AssetKey("raw_episodes")).run_id == episodes_before


def test_failed_materialisation_keeps_the_last_good_artifact(materialised, monkeypatch):
    home, instance, _ = materialised
    store = ArtifactStore(root=str(home))
    before = store.data_version("arrow_frames", "lift")
    import assets.arrow_frames as stage

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(stage, "save_triplets", broken)
    defs = build_definitions("tiny", str(home))
    job = defs.resolve_implicit_job_def_def_for_assets([AssetKey("arrow_frames")]).get_subset(
        asset_selection={AssetKey("arrow_frames")})
    result = job.execute_in_process(instance=instance, partition_key="lift", raise_on_error=False)
    assert not result.success
    assert store.data_version("arrow_frames", "lift") == before


def test_a_killed_episode_collection_resumes_where_it_stopped(materialised, monkeypatch):
    """raw_episodes keeps each finished demonstration in a journal beside the artifact: a run that dies
    part-way keeps the last good episodes, and the next run replays the journal instead of re-simulating."""
    home, instance, _ = materialised
    store = ArtifactStore(root=str(home))
    before = store.data_version("raw_episodes", "lift")
    episodes_before = read_episodes(store.path("raw_episodes", "lift") / DATASET_DIR, "lift")
    import assets.episodes as stage

    real_write = stage.write_episodes

    def dies_after_two(episodes, *args, **kwargs):
        next(episodes), next(episodes)
        raise RuntimeError("killed")

    monkeypatch.setattr(stage, "write_episodes", dies_after_two)
    defs = build_definitions("tiny", str(home))
    job = defs.resolve_implicit_job_def_def_for_assets([AssetKey("raw_episodes")]).get_subset(
        asset_selection={AssetKey("raw_episodes")})
    assert not job.execute_in_process(instance=instance, partition_key="lift", raise_on_error=False).success
    assert store.data_version("raw_episodes", "lift") == before
    journals = list((home / "artifacts" / "raw_episodes").glob(".lift.journal-*"))
    assert len(journals) == 1 and len(list(journals[0].glob("*.npz"))) >= 2

    monkeypatch.setattr(stage, "write_episodes", real_write)
    result = job.execute_in_process(instance=instance, partition_key="lift")
    meta = result.get_asset_materialization_events()[0].materialization.metadata
    assert meta["attempts_from_journal"].value >= 2 and meta["episodes"].value == len(episodes_before)
    assert not list((home / "artifacts" / "raw_episodes").glob(".lift.journal-*"))
    episodes_after = read_episodes(store.path("raw_episodes", "lift") / DATASET_DIR, "lift")
    assert [e.seed for e in episodes_after] == [e.seed for e in episodes_before]
    for old, new in zip(episodes_before, episodes_after):
        assert np.array_equal(old.images, new.images) and np.array_equal(old.actions, new.actions)


def test_automation_conditions_and_a_sensor_that_starts_stopped(monkeypatch):
    """Declarative automation: episodes on the retraining cron, the rest eager downstream; the sensor that
    evaluates them is off unless SWEET_AUTOMATION=on; the renderer stages retry."""
    from dagster import DefaultSensorStatus

    from assets.definitions import build_definitions

    defs = build_definitions("tiny", "/tmp/unused-home")
    graph = defs.resolve_asset_graph()
    labels = {k.to_user_string(): (graph.get(k).automation_condition.get_label()
                                   if graph.get(k).automation_condition else None) for k in graph.toposorted_asset_keys}
    assert labels["raw_episodes"].startswith("on_cron(")
    assert labels["planner_lora"] == labels["mixed_dataset"] == labels["evaluation_report"] == "eager"
    assert defs.resolve_sensor_def("sweet_automation").default_status == DefaultSensorStatus.STOPPED
    monkeypatch.setenv("SWEET_AUTOMATION", "on")
    assert build_definitions("tiny", "/tmp/unused-home").resolve_sensor_def(
        "sweet_automation").default_status == DefaultSensorStatus.RUNNING
    assert defs.resolve_assets_def("raw_episodes").op.retry_policy.max_retries == 2
    assert labels["imported_recordings"] is None  # imported by the drop-folder sensor, not by a condition
    assert defs.resolve_sensor_def("sweet_recordings").default_status == DefaultSensorStatus.STOPPED


def test_the_report_refuses_while_a_declared_input_is_missing(tmp_path):
    """The report reads its declared inputs only; with one never materialised it names it instead of
    writing a report with a hole."""
    from dagster import Failure

    from assets.report import _require_inputs, declared_inputs
    from resources import ArtifactStore

    store = ArtifactStore(root=str(tmp_path))
    inputs = declared_inputs(["lift"], blocks=2)
    assert ("closed_loop_eval", "lift|mix@b1") in inputs and ("evaluation_plans", "lift") in inputs
    assert ("replay_baseline", "lift") in inputs and ("replay_baseline", "can") not in inputs
    assert not any(n == "closed_loop_eval" and p.startswith("can") for n, p in inputs)
    assert ("trained_predictor", "lift|mix") in inputs and ("video_baseline", "square") in inputs
    for name, partition in inputs:
        if (name, partition) != ("filtered_edits", "can"):
            with store.write(name, partition) as tmp:
                (tmp / "x").write_text("1")
    with pytest.raises(Failure, match=r"1 were never materialised: filtered_edits\[can\]"):
        _require_inputs(store, ["lift"], 2)
    with store.write("filtered_edits", "can") as tmp:
        (tmp / "x").write_text("1")
    _require_inputs(store, ["lift"], 2)
