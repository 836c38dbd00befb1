"""The whole graph on the tiny profile: data stages for every task, planner (base + LoRA), the video
baseline, edits, the edit filter and mixed dataset, the three predictor variants, the closed-loop
table (lift only) and the report, opened in headless Chromium. The graph is built once per test session
(conftest.py's `pipeline`, this module's own copy); test_pipeline_gpu_backends.py and
test_pipeline_operations.py change copies of their own."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from dagster import AssetKey
from safetensors.numpy import load_file
from tiny_pipeline import stale_after

from assets.definitions import build_definitions
from assets.main import run_pipeline
from assets.report import closed_loop_trials, merged_curve, merged_success_rows
from resources.artifacts import probe_floor
from sweet_pipeline.evaluation.closed_loop import load_seed_plans
from sweet_pipeline.keyframes.annotate import ends_closed
from sweet_pipeline.keyframes.triplets import load_triplets
from sweet_pipeline.planner.exemplars import ExemplarBank


def test_planner_artifacts_and_lineage(pipeline):
    store, _ = pipeline
    lora = store.manifest("planner_lora", None)
    assert lora["inputs"]["planner_base"] == store.data_version("planner_base", None)
    assert set(lora["inputs"]) >= {"arrow_frames[lift]", "arrow_frames[can]", "arrow_frames[square]"}
    assert (store.path("planner_lora", None) / "kontext_tiny_lora.safetensors").exists()
    bank, strength, cue_radius = ExemplarBank.load(store.path("planner_lora", None))
    # the training transitions of every task, then a task's 4 counterfactual exemplars in the other gripper state
    # and, for Can and Square, 2 displaced ones in the demonstration's own (tiny profile)
    assert strength == 0.3 and len(bank) == 2 * 2 + 3 * 2 + 3 * 2 + 3 * 4 + 2 * 2
    # the tiny profile's kept gripper window travels with the LoRA
    assert ExemplarBank.stored_kept_window(store.path("planner_lora", None))[0] == 8
    assert set(lora["inputs"]) >= {f"counterfactual_exemplars[{t}]" for t in ("lift", "can", "square")}
    for task, same in (("lift", 0), ("can", 2), ("square", 2)):
        summary = json.loads((store.path("counterfactual_exemplars", task) / "counterfactuals.json").read_text())
        _, infos = load_triplets(store.path("counterfactual_exemplars", task))
        assert summary["exemplars"] == len(infos) == 4 + same
        assert (summary["other_state"], summary["same_state"]) == (4, same)
        assert [c["flip_fraction"] for c in summary["configs"]] == [1.0] + [0.0] * bool(same)
        # the first 4 end in the other gripper state than their transition's demonstrations, the rest in the same
        demo = {i.step: i.gripper_transition for i in load_triplets(store.path("arrow_frames", task))[1]}
        flipped = [ends_closed(i.gripper_transition) != ends_closed(demo[i.step]) for i in infos]
        assert flipped == [True] * 4 + [False] * same
        # the task-state probe trained on them too: two training episodes are too few to hold one back
        assert store.manifest("task_state_probe", task)["inputs"]["counterfactual_exemplars"] == \
            store.data_version("counterfactual_exemplars", task)
        assert probe_floor(store, task, "displaced") == {} and probe_floor(store, task)["gripper_px"] >= 0
    # the cue-following planner: cue-aware retrieval (0.5 px at 64 px), edits anchored on the retrieved keyframe
    assert cue_radius == 0.5 / 64
    stored = json.loads((store.path("planner_lora", None) / "config.json").read_text())
    assert stored["anchor_on_init"] is True and stored["lora_trains_change_head"] is True
    assert (store.path("planner_lora", None) / "kontext_tiny_change_head.safetensors").exists()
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
    assert methods == {"kontext-tiny+arrow", "kontext-tiny (language only)", "identity", "nearest training keyframe",
                       "kontext-tiny+arrow (from noise)"}  # the profile's planner starts from retrieved keyframes
    assert all(r["retrieval_strength"] == 0.3 for r in records["single_step"])
    assert {r["split"] for r in rows} == {"heldout", "unseen"}  # seen-scene and unseen-scene held-out rows
    for r in rows:
        assert r["n"] == horizon  # one held-out and one unseen-scene episode in the tiny profile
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
    # both candidate sources are scored: single-step edits and the successive plans' keyframes
    assert {e["source"] for e in verdict["edits"]} == {"single_step", "plan"} == set(verdict["per_source"])
    assert {g["source"] for g in index["edited_goals"]} <= set(index["edited_goal_sources"])
    assert index["chunks_per_variant"]["real"] > 0


def test_predictor_variants_and_closed_loop_table(pipeline):
    from sweet_pipeline.predictor.modeling_goal_diffusion import GoalPolicy

    store, instance = pipeline
    for variant in ("real", "gen", "mix"):
        manifest = store.manifest("trained_predictor", f"lift|{variant}")
        assert manifest["inputs"]["mixed_dataset[lift]"] == store.data_version("mixed_dataset", "lift")
    GoalPolicy.from_pretrained(store.path("trained_predictor", "lift|mix"))
    # the goals as the encoders get them: rows of (current frame, real goal, edited goal), 2x enlarged
    strip = cv2.imread(str(store.path("trained_predictor", "lift|mix") / "goals.png"))
    size = json.loads((store.path("trained_predictor", "lift|mix") / "sweet_predictor.json").read_text())[
        "settings"]["image_size"]
    assert strip is not None and strip.shape[1] == 3 * 2 * size and strip.shape[0] % (2 * size) == 0
    # one partition per variant x seed block (tiny: two blocks of one seed), each with its own cells
    plans = load_seed_plans(store.path("evaluation_plans", "lift"))
    assert sorted(plans) == [910_000, 910_001] and all(set(p.plans) == {"expert", "scene"} for p in plans.values())
    for variant in ("real", "gen", "mix"):
        for block, seed in enumerate(sorted(plans)):
            eval_dir = store.path("closed_loop_eval", f"lift|{variant}@b{block}")
            table = json.loads((eval_dir / "success_rates.json").read_text())
            cells = {(r["variant"], r["target"], r["mode"], r["cues"]) for r in table}
            # every Mix/generated cell also with cues from the scene: what a user without an expert gets
            assert cells == {(variant, t, "one-shot", "expert") for t in ("generated", "real")} | ({
                ("mix", "generated", "feedback", "expert"), ("mix", "generated", "one-shot", "scene")}
                if variant == "mix" else set())
            trials = json.loads((eval_dir / "trials.json").read_text())
            assert {t["seed"] for t in trials} == {seed}
            videos = [eval_dir / t["video"] for t in trials if t.get("video")]
            assert all(v.stat().st_size > 0 for v in videos) and bool(videos) == (block == 0)  # eval_videos = 1
            manifest = store.manifest("closed_loop_eval", f"lift|{variant}@b{block}")
            assert manifest["inputs"][f"trained_predictor[lift|{variant}]"] == store.data_version(
                "trained_predictor", f"lift|{variant}")
            assert manifest["inputs"]["evaluation_plans[lift]"] == store.data_version("evaluation_plans", "lift")
    # Table 2 merges the blocks: two trials a cell
    merged = merged_success_rows(closed_loop_trials(store, "lift", 2), "lift", 2)
    assert len(merged) == 8 and all(r["trials"] == 2 and 0 <= r["success_rate"] <= 1 for r in merged)
    assert next(r for r in merged if r["variant"] == "gen")["source"] == [
        "closed_loop_eval[lift|gen@b0]", "closed_loop_eval[lift|gen@b1]"]
    # the profile runs the predictor stage on lift only
    assert not store.path("trained_predictor", "can|mix").exists()


def test_video_baseline_metrics_and_latency(pipeline):
    store, _ = pipeline
    model = store.manifest("video_baseline_model", None)
    assert model["inputs"]["planner_lora"] == store.data_version("planner_lora", None)
    assert (store.path("video_baseline_model", None) / "wan_tiny.safetensors").exists()
    for task in ("lift", "can", "square"):
        rows = json.loads((store.path("video_baseline", task) / "metrics.json").read_text())
        methods = {r["method"] for r in rows}
        assert {"wan-tiny+arrow", "wan-tiny (language only)", "kontext-tiny+arrow", "identity"} <= methods
        assert all(0 <= r["ssim"] <= 1 and r["lpips"] is None and r["lpips_unavailable"] for r in rows)
        assert {r["split"] for r in rows} == {"heldout", "unseen"}
        assert {r["method"] for r in rows if r["split"] == "unseen"} == methods  # every method on both splits
        latency_rows = json.loads((store.path("video_baseline", task) / "latency.json").read_text())
        latency = {r["method"]: r for r in latency_rows}
        assert latency["wan-tiny"]["seconds_per_plan"] > 0 and latency["kontext-tiny"]["seconds_per_plan"] > 0
        clips = load_file(str(store.path("video_baseline", task) / "video.safetensors"))
        assert clips["clips_with_arrow"].shape[1] == 2  # tiny profile: 3-frame clips = condition + 2 generated
        assert clips["plans"].shape[:2] == clips["editor_plans"].shape[:2]


def test_success_curve_from_snapshots(pipeline):
    store, _ = pipeline
    snapshot = store.path("trained_predictor", "lift|mix") / "snapshots" / "step-000002"
    assert (snapshot / "model.safetensors").exists()
    assert not (store.path("trained_predictor", "lift|real") / "snapshots").exists()
    # eval_curve_trials = 1: the first seed only, which is block 0's
    curve = json.loads((store.path("closed_loop_eval", "lift|mix@b0") / "success_curve.json").read_text())
    assert [c["step"] for c in curve] == [2, 3] and all(c["trials"] == 1 for c in curve)
    assert not (store.path("closed_loop_eval", "lift|mix@b1") / "success_curve.json").exists()
    assert [(c["step"], c["trials"]) for c in merged_curve(store, "lift", 2)] == [(2, 1), (3, 1)]


def test_report_json_has_every_table_and_lineage(pipeline):
    store, _ = pipeline
    latest = Path(store.root) / "reports" / "latest"
    assert latest.is_symlink() and (latest / "report.html").exists()
    report = json.loads((latest / "report.json").read_text())
    kf = report["keyframe_metrics"]
    assert {(r["dataset"], r["method"]) for r in kf} >= {(f"robomimic-{t}", m) for t in ("lift", "can", "square")
                                                         for m in ("wan-tiny+arrow", "kontext-tiny+arrow",
                                                                   "kontext-tiny (language only)", "identity")}
    assert all(set(r) >= {"dataset", "split", "method", "mse", "psnr", "ssim", "lpips", "task_state_error"} for r in kf)
    drops = {(d["dataset"], d["method"]): d for d in report["scene_drops"]}
    assert ("robomimic-lift", "identity") in drops
    seen = next(r for r in kf if (r["dataset"], r["method"], r["split"]) == ("robomimic-lift", "identity", "heldout"))
    assert drops[("robomimic-lift", "identity")]["ssim_seen"] == seen["ssim"]
    sr = report["success_rates"]
    assert {(r["variant"], r["target"]) for r in sr if r["mode"] == "one-shot" and r["cues"] == "expert"} == {
        (v, t) for v in ("real", "gen", "mix") for t in ("generated", "real")}
    assert all(set(r) >= {"task", "variant", "target", "trials", "successes", "success_rate", "endpoint_mse"}
               for r in sr)
    # Table 2's simplest baseline on the same seeds: the nearest training demo replayed open loop
    replay = [r for r in sr if r["variant"] == "nearest-demo replay"]
    assert [(r["task"], r["trials"], r["source"]) for r in replay] == [("lift", 2, ["replay_baseline[lift]"])]
    trials = json.loads((store.path("replay_baseline", "lift") / "trials.json").read_text())
    assert sorted(t["seed"] for t in trials) == sorted({t["seed"] for t in closed_loop_trials(store, "lift", 2)})
    assert all(t["demo_index"] >= 0 and t["start_distance_m"] >= 0 for t in trials)
    assert {r["method"] for r in report["latency"]} == {"wan-tiny", "kontext-tiny", "kontext-tiny (from noise)"}
    assert all(r["device"] == "cpu" for r in report["latency"])
    control = {r["task"]: r for r in report["controllability"]}
    assert set(control) == {"lift", "can", "square"} and all(r["available"] for r in control.values())
    assert all(r["displaced_cues"] > 0 and r["cue_following_px"] >= 0 and -5 < r["shift_response"] < 5
               for r in control.values())
    # the held-out plans' object check ran on every split with episodes, and on the true keyframes beside it
    for r in control.values():
        for split, objects in r["plan_objects"].items():
            assert split in ("heldout", "unseen") and objects["episodes"] > 0
            assert sum(objects["counts"].values()) == objects["keyframes"] == objects["true_keyframes"]["keyframes"]
    lineage = report["lineage"]
    assert lineage["trained_predictor[lift|mix]"]["data_version"] == store.data_version("trained_predictor", "lift|mix")
    assert all(lineage[f"closed_loop_eval[lift|{v}@b{b}]"]["run_id"]  # the Dagster runs that produced Table 2
               for v in ("real", "gen", "mix") for b in (0, 1))
    assert lineage["evaluation_plans[lift]"]["data_version"] == store.data_version("evaluation_plans", "lift")
    for row in kf + sr + report["latency"] + report["controllability"] + report["cost"]:
        sources = row["source"] if isinstance(row["source"], list) else [row["source"]]
        assert sources and all(s in lineage for s in sources), row["source"]  # every number is traceable


def test_report_opens_in_headless_chromium(pipeline, tmp_path):
    """Debian's chromium, started by the test through Playwright: every picture and animation loads,
    the tables are there; a screenshot is saved."""
    from sweet_pipeline.evaluation.browser import inspect_page

    store, _ = pipeline
    info = inspect_page(Path(store.root) / "reports" / "latest" / "report.html", tmp_path / "report.png")
    images, tables = info["images"], info["tables"]
    assert images and all(i["ok"] for i in images), [i for i in images if not i["ok"]]
    assert any(i["type"].startswith("image/webp") for i in images)  # the rollout animations
    assert any(i["type"].startswith("image/png") for i in images)
    for table in ("keyframe-metrics", "controllability", "success-rates", "latency", "filter-stats", "lineage-table"):
        assert tables.get(table, 0) > 0, (table, tables)
    assert (tmp_path / "report.png").stat().st_size > 10_000


def test_sweet_plan_uses_the_lora_exemplars_and_refuses_unknown_text(pipeline, tmp_path, capsys):
    from sweet_pipeline.cli import main as sweet
    from sweet_pipeline.keyframes.triplets import load_triplets

    store, _ = pipeline
    arrays, _ = load_triplets(store.path("arrow_frames", "lift"))
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), arrays["source_frames"][0][:, :, ::-1])
    dirs = ["--planner", str(store.path("planner_base", None)), "--lora", str(store.path("planner_lora", None))]
    assert sweet(["plan", "--image", str(image), "--task", "lift", "--out", str(tmp_path / "plan.png"), *dirs]) == 0
    strip = cv2.imread(str(tmp_path / "plan.png"))
    assert strip is not None and strip.shape[1] > 3 * 64  # input + 2 keyframes
    new_text = ["plan", "--image", str(image), "--task", "lift", "--text", "wave at the camera",
                "--out", str(tmp_path / "new.png"), *dirs]
    assert sweet(new_text) == 2
    assert "no training transition with the prompt 'Lift the red cube. Step1: wave at the camera'" in \
        capsys.readouterr().err
    assert sweet([*new_text, "--retrieval-strength", "0"]) == 0


def test_sweet_lineage_traces_a_table_2_number_down_to_the_episodes(pipeline, capsys):
    from sweet_pipeline.cli import main as sweet

    store, _ = pipeline
    assert sweet(["lineage", "success_rates.lift.mix.generated", "--home", store.root]) == 0
    out = capsys.readouterr().out
    chain = ["closed_loop_eval[lift|mix@b0]", "closed_loop_eval[lift|mix@b1]", "evaluation_plans[lift]",
             "trained_predictor[lift|mix]", "mixed_dataset[lift]", "filtered_edits[lift]",
             "edited_targets[lift]", "planner_lora", "planner_base", "raw_episodes[lift]"]
    for key in chain:
        assert f"{key}  data {store.data_version(*_split(key))}" in out, key
    assert "trained_predictor[lift|real]" not in out  # the row is Mix's: the other checkpoints are not its lineage
    assert sweet(["lineage", "success_rates.lift", "--home", store.root]) == 2  # ambiguous: says so
    assert "rows match" in capsys.readouterr().err
    report = json.loads((Path(store.root) / "reports" / "latest" / "report.json").read_text())
    editor = next(r["method"] for r in report["keyframe_metrics"]
                  if r["dataset"] == "robomimic-can" and r["method"].endswith("+arrow"))
    assert sweet(["lineage", f"keyframe_metrics.can.{editor}", "--home", store.root]) == 0
    out = capsys.readouterr().out  # Table 1 rows come from the video-baseline evaluation, which scored both
    assert "video_baseline[can]" in out and "planner_lora" in out and "raw_episodes[can]" in out
    assert sweet(["lineage", f"keyframe_metrics.can.unseen.{editor}", "--home", store.root]) == 0


def _split(key: str):
    from sweet_pipeline.lineage import split_key

    return split_key(key)


def test_two_user_arrows_on_one_frame_plan_keyframes_that_follow_them(pipeline, tmp_path):
    """`sweet plan --arrow` on one Lift frame with two arrows that end past one or the other training
    grasp keyframe's gripper: each plan's keyframe is built from the keyframe its arrow points at (the
    cue-aware, anchored planner), so the two planned grippers differ in the arrows' direction."""
    from sweet_pipeline.cli import main as sweet
    from sweet_pipeline.keyframes.triplets import load_triplets

    store, _ = pipeline
    bank, _, _ = ExemplarBank.load(store.path("planner_lora", None))
    from sweet_pipeline.tasks import get_task_spec

    grasp = get_task_spec("lift").subtask_prompt(1)
    # the tiny profile's two training episodes' grasp keyframes (closed; the counterfactual exemplars end open)
    a, b = [k for k, p in enumerate(bank.prompts) if p == grasp and bank.end_closed[k]]
    ends = bank.end_points[[a, b]] * 64
    away = (ends[0] - ends[1]) / max(np.linalg.norm(ends[0] - ends[1]), 1e-6)
    arrays, infos = load_triplets(store.path("arrow_frames", "lift"))
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), arrays["source_frames"][0][:, :, ::-1])
    start = np.array(infos[0].start_point) * 64
    dirs = ["--planner", str(store.path("planner_base", None)), "--lora", str(store.path("planner_lora", None))]
    planned = []
    for end in (ends[0] + 2 * away, ends[1] - 2 * away):  # past a, past b, along the line through both
        arrow = ",".join(f"{v:.2f}" for v in (*start, *np.clip(end, 0, 64)))
        assert sweet(["plan", "--image", str(image), "--task", "lift", "--arrow", arrow, "--out",
                      str(tmp_path / "plan.png"), "--keyframes", str(tmp_path / arrow), *dirs]) == 0
        planned.append(cv2.imread(str(tmp_path / arrow / "k1.png"))[:, :, ::-1].astype(float))
    exemplars = bank.targets[[a, b]].astype(float)
    for k, keyframe in enumerate(planned):  # each plan is nearer the keyframe its arrow points at
        distance = [np.abs(keyframe - e).mean() for e in exemplars]
        assert distance[k] < distance[1 - k], (k, distance)


def test_sweet_plan_keep_gripper_px_overrides_the_window_stored_with_the_lora(pipeline, tmp_path, monkeypatch,
                                                                             capsys):
    """--keep-gripper-px reaches the planner that makes the plan (default: the window stored with the LoRA), and
    a negative side is refused by name. The tiny graph's edit equals its retrieved keyframe, so its pixels cannot
    tell windows apart; test_planner checks what a window does to the pixels."""
    import sweet_pipeline.planner.base as planner_base
    from sweet_pipeline.cli import main as sweet
    from sweet_pipeline.keyframes.triplets import load_triplets

    real_plan, windows = planner_base.plan, []

    def spy(planner, *args, **kwargs):
        windows.append((planner.keep_retrieved_gripper_px, planner.keep_window_on))
        return real_plan(planner, *args, **kwargs)

    monkeypatch.setattr(planner_base, "plan", spy)
    store, _ = pipeline
    lora = store.path("planner_lora", None)
    arrays, infos = load_triplets(store.path("arrow_frames", "lift"))
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), arrays["source_frames"][0][:, :, ::-1])
    arrow = ",".join(f"{64 * v:.2f}" for v in (*infos[0].start_point, *infos[0].end_point))
    dirs = ["--planner", str(store.path("planner_base", None)), "--lora", str(lora)]
    for side, on in ((None, None), ("24", None), ("0", None), (None, "cue")):
        option = ([] if side is None else ["--keep-gripper-px", side]) + \
            ([] if on is None else ["--keep-window-on", on])
        assert sweet(["plan", "--image", str(image), "--task", "lift", "--arrow", arrow, *option,
                      "--out", str(tmp_path / f"plan{side}{on}.png"), *dirs]) == 0
    stored, stored_on = ExemplarBank.stored_kept_window(lora)
    # the tiny profile, like the cpu one, centres the window on the retrieved exemplar's gripper
    assert stored > 0 and stored_on == "retrieved"
    assert windows == [(stored, stored_on), (24.0, stored_on), (0.0, stored_on), (stored, "cue")], windows
    with pytest.raises(SystemExit) as refused:
        sweet(["plan", "--image", str(image), "--task", "lift", "--keep-gripper-px", "-1",
               "--out", str(tmp_path / "x.png"), *dirs])
    assert refused.value.code == 2 and "--keep-gripper-px" in capsys.readouterr().err


# --- configuration changes: exactly the assets that read a setting go stale -----------------------------

def test_changing_nothing_marks_nothing_stale(pipeline):
    assert stale_after(pipeline, {}) == set()


def test_a_filter_threshold_marks_the_filter_and_its_downstream_stale(pipeline):
    assert stale_after(pipeline, {"edit_filter": {"background_psnr_min": 1.0}}) == {
        "filtered_edits", "mixed_dataset", "trained_predictor", "closed_loop_eval", "evaluation_report"}


def test_an_evaluation_setting_marks_only_the_evaluation_and_report_stale(pipeline):
    assert stale_after(pipeline, {"eval_seed_base": 920_000}) == {"evaluation_plans", "replay_baseline",
                                                                    "closed_loop_eval", "evaluation_report"}
    # a trial-only setting leaves the plans alone
    assert stale_after(pipeline, {"eval_videos": 0}) == {"closed_loop_eval", "evaluation_report"}


def test_the_retraining_job_rebuilds_exactly_what_a_change_made_stale(pipeline):
    """The scheduled retraining run (no data refresh here, to keep the test short) after an evaluation-only
    change: only the evaluation stage (plans, replay baseline, closed loop) and the report rebuild, as stage
    runs tagged with the retraining run."""
    from dagster import DagsterRunStatus, RunsFilter

    from assets.retraining import RETRAINING_RUN_TAG

    store, instance = pipeline
    kept = {k: store.data_version(*k) for k in (("raw_episodes", "lift"), ("planner_lora", None),
                                                ("trained_predictor", "lift|mix"))}
    change = {"eval_seed_base": 921_000}
    replay = store.data_version("replay_baseline", "lift")
    defs = build_definitions("tiny", store.root, overrides=change)
    result = defs.resolve_job_def("sweet_retraining").execute_in_process(
        instance=instance, run_config={"ops": {"rebuild_stale_stages": {"config": {"refresh_data": False}}}})
    assert result.success
    stage_runs = instance.get_runs(RunsFilter(tags={RETRAINING_RUN_TAG: result.run_id}))
    # one run for the task's plans and replay baseline, one per variant x seed block, one for the report
    assert sorted(r.job_name for r in stage_runs) == ["sweet_evaluation"] * 6 + ["sweet_evaluation_plans",
                                                                                 "sweet_report"]
    assert all(r.status == DagsterRunStatus.SUCCESS for r in stage_runs)
    assert {k: store.data_version(*k) for k in kept} == kept
    assert store.data_version("replay_baseline", "lift") != replay  # its seeds moved with the block
    assert stale_after(pipeline, change) == set()


def test_more_trials_run_only_the_new_seeds(pipeline):
    """An evaluation-only change that keeps the predictors and planner: more trials add a seed block; the
    blocks already run reuse their trials (same seeds, same cells) and keep their data versions, the plans
    reuse theirs, and only the new block's seed runs."""
    from dagster import AssetRecordsFilter

    store, instance = pipeline
    settings = {"eval_seed_base": 921_000}
    assert run_pipeline(build_definitions("tiny", store.root, overrides=settings), instance, ["lift"],
                        stages=["evaluation"])
    blocks = [f"lift|{v}@b{b}" for v in ("real", "gen", "mix") for b in (0, 1)]
    before = {p: json.loads((store.path("closed_loop_eval", p) / "trials.json").read_text()) for p in blocks}
    versions = {p: store.data_version("closed_loop_eval", p) for p in blocks}
    assert {r["seed"] for r in before["lift|mix@b1"]} == {921_001}
    assert run_pipeline(build_definitions("tiny", store.root, overrides={**settings, "eval_trials": 3}), instance,
                        ["lift"], stages=["evaluation"])
    assert {p: store.data_version("closed_loop_eval", p) for p in blocks} == versions
    for p in blocks:
        assert json.loads((store.path("closed_loop_eval", p) / "trials.json").read_text()) == before[p]
    new = json.loads((store.path("closed_loop_eval", "lift|mix@b2") / "trials.json").read_text())
    assert {r["seed"] for r in new} == {921_002} and len(new) == len(before["lift|mix@b1"])
    plans = instance.fetch_materializations(AssetRecordsFilter(asset_key=AssetKey("evaluation_plans"),
                                                               asset_partitions=["lift"]), limit=1).records[0]
    assert plans.asset_materialization.metadata["reused_seeds"].value == 2
    mix = instance.fetch_materializations(AssetRecordsFilter(asset_key=AssetKey("closed_loop_eval"),
                                                             asset_partitions=["lift|mix@b1"]), limit=1).records[0]
    assert mix.asset_materialization.metadata["reused_trials"].value == len(before["lift|mix@b1"])
    for r in before["lift|mix@b0"]:
        if r.get("video"):  # a reused trial's video came along with it
            assert (store.path("closed_loop_eval", "lift|mix@b0") / r["video"]).exists()


def test_stage_times_account_for_every_run_and_step_of_the_main_job(pipeline):
    from benchmarks.stage_times import markdown, stage_times

    _, instance = pipeline
    times = stage_times(instance)
    assert {"data", "planner", "edits", "predictor", "evaluation", "report"} <= set(times["stages"])
    steps = {s["step"] for s in times["steps"]}
    assert steps >= {"raw_episodes", "planner_base", "closed_loop_eval", "evaluation_report"}
    assert 0 < max(times["stages"].values()) <= times["span_seconds"]
    table = markdown(times)
    assert "| data |" in table and "| evaluation | closed_loop_eval | lift\\|mix@b0 |" in table


