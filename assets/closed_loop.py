"""Stage 8: closed-loop evaluation in robosuite: the paper's Table 2 for one task (predictor variant x
target type), plus the feedback-replanning mode, on held-out seeds."""

import json
import shutil
import time

from dagster import AssetExecutionContext, DataVersion, Failure, MaterializeResult, MetadataValue, asset

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    BASE,
    CLOSED_LOOP,
    DATASET_DIR,
    EPISODES,
    LORA,
    PREDICTOR,
    SNAPSHOTS_DIR,
    SUCCESS_CURVE_FILE,
    SUCCESS_TABLE_FILE,
    TRIALS_FILE,
    load_episodes,
    planner_dirs,
    predictor_key,
)
from resources.metadata import renderer_retry_policy, version_of
from resources.partitions import task_partitions
from resources.pools import SIMULATION_POOL
from sweet_pipeline.evaluation.closed_loop import TrialSpec, evaluate, merge_results, reusable_results
from sweet_pipeline.evaluation.stats import success_table
from sweet_pipeline.predictor.configuration_goal_diffusion import VARIANTS
from sweet_pipeline.tasks import get_task_spec

ASSET = CLOSED_LOOP
CODE_VERSION = "closed-loop-6"  # 6: scripted step budgets (Can); 5: robomimic trials from held-out demos
REUSE_FILE = "reuse.json"  # what the trials depended on: a later evaluation with the same reuses them
CURVE_TRIALS_FILE = "curve_trials.json"


def trial_plan(sweet_config: SweetConfig, seed_index: int) -> list[TrialSpec]:
    video = seed_index < sweet_config.eval_videos
    trials = [TrialSpec(v, t, "one-shot", video) for v in VARIANTS for t in ("generated", "real")]
    if sweet_config.eval_feedback:
        trials.append(TrialSpec("mix", "generated", "feedback", video))
    if sweet_config.eval_scene_cues:
        trials.append(TrialSpec("mix", "generated", "one-shot", video, cues="scene"))
    return trials


def _cue_tag(cues: str) -> str:
    return "" if cues == "expert" else f"_{cues}_cues"


def _cm2(value: float | None) -> str:
    return "" if value is None else f"{1e4 * value:.2f}"


def success_curve(context, sweet_config: SweetConfig, store: ArtifactStore, task: str, seeds: list[int],
                  final_results: list[dict], previous: list[dict], out_dir) -> list[dict]:
    """Success of the Mix predictor's training snapshots (generated targets, one-shot) on the first
    ``eval_curve_trials`` seeds; the last point is the final policy's trials on the same seeds. The snapshot
    trials go to ``out_dir``; those in ``previous`` (the last evaluation's, when it had the same inputs) are
    reused."""
    n = min(sweet_config.eval_curve_trials, len(seeds))
    root = store.path(PREDICTOR, predictor_key(task, "mix")) / SNAPSHOTS_DIR
    if not n or not root.exists():
        return []
    snapshots = {p.name: str(p) for p in sorted(root.glob("step-*"))}
    reused, to_run = reusable_results(previous, seeds[:n],
                                      lambda s: [TrialSpec(name, "generated", "one-shot") for name in snapshots])
    context.log.info(f"{task}: success curve: {len(snapshots)} Mix snapshots x {n} seeds "
                     f"({len(reused)} trials reused from the last evaluation)")
    new = evaluate(task, sweet_config.image_size, snapshots, list(to_run), lambda s: to_run[s],
                   planner_dirs=tuple(str(d) for d in planner_dirs(store)), device=sweet_config.device,
                   planner_steps=None, workers=sweet_config.eval_workers,
                   expert_noise=sweet_config.expert_noise) if to_run else []
    results = merge_results(reused, new)
    (out_dir / CURVE_TRIALS_FILE).write_text(json.dumps(results, indent=1))
    final = [r for r in final_results if r["seed"] in seeds[:n] and r.get("variant") == "mix"
             and r["target"] == "generated" and r["mode"] == "one-shot"]
    rows = []
    for name, group in [*((k, [r for r in results if r.get("variant") == k]) for k in snapshots),
                        (f"step-{sweet_config.predictor_training_for(task).steps:06d}", final)]:
        table = success_table(group)
        if not table:  # every seed excluded (the expert failed on it)
            continue
        cell = table[0]
        rows.append({"step": int(name.split("-")[1]), "trials": cell["trials"], "successes": cell["successes"],
                     "success_rate": cell["success_rate"], "ci_low": cell["ci_low"], "ci_high": cell["ci_high"]})
    return rows


def _previous_trials(store: ArtifactStore, task: str, reuse: dict):
    """The last evaluation's trial results and snapshot-curve trials, and its directory, when it depended on
    exactly ``reuse``; otherwise nothing to reuse."""
    root = store.path(ASSET, task)
    try:
        if json.loads((root / REUSE_FILE).read_text()) == json.loads(json.dumps(reuse, sort_keys=True)):
            curve = root / CURVE_TRIALS_FILE
            return (json.loads((root / TRIALS_FILE).read_text()),
                    json.loads(curve.read_text()) if curve.exists() else [], root.resolve())
    except (OSError, ValueError):  # no last evaluation, or one from before reuse.json
        pass
    return [], [], root


@asset(
    retry_policy=renderer_retry_policy(), pool=SIMULATION_POOL,
    name=ASSET, partitions_def=task_partitions, deps=[PREDICTOR, LORA, BASE, EPISODES], code_version=CODE_VERSION,
    group_name="evaluation", kinds={"robosuite", "mujoco"},
    description="Closed-loop trials on held-out seeds: each predictor variant (Real/Gen/Mix-trained) tracks "
    "generated (one-shot plan from the first frame) or real (expert keyframes of the same initial state) "
    "targets; success by the env's own check in the last subgoal, endpoint MSE for the others. MP4s of the "
    "first trials with the target keyframe beside the camera.",
)
def closed_loop_eval(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(ASSET)
    keys = {v: predictor_key(task, v) for v in VARIANTS}
    inputs = {f"{PREDICTOR}[{k}]": store.data_version(PREDICTOR, k) for k in keys.values()}
    inputs.update({BASE: store.data_version(BASE, None), LORA: store.data_version(LORA, None),
                   **store.input_versions([EPISODES], task)})  # robomimic sources start trials from its demos
    demo_dataset = None
    if sweet_config.source_for(task).kind == "robomimic":
        # the authors' protocol: each trial starts from a held-out demo's first state (never trained on)
        demo_dataset = store.path(EPISODES, task) / DATASET_DIR
        held = [e.meta["episode_index"] for e in load_episodes(store, task, with_images=False)
                if e.meta["split"] == "heldout"]
        seeds = held[: sweet_config.eval_trials]
        if not seeds:
            raise Failure(f"{task}: the robomimic source has no held-out demos to start trials from (heldout)")
        protocol = f"robomimic demos: reset, first state of {len(seeds)} held-out demos, 10 zero-action steps"
    else:
        seeds = [sweet_config.eval_seed_base + i for i in range(sweet_config.eval_trials)]
        protocol = f"held-out seeds {seeds[0]}-{seeds[-1]}" if seeds else "no trials"
    index_of = {s: i for i, s in enumerate(seeds)}
    trials = trial_plan(sweet_config, 0)
    # Trials are seeded per seed: those the last evaluation ran with the same predictors, planner, protocol,
    # trial settings and code are reused, so more trials or an overlapping seed block run only what is new.
    budgets = list(get_task_spec(task).step_budgets(scripted=demo_dataset is None))
    reuse = {"code_version": CODE_VERSION, "inputs": inputs, "protocol": "robomimic" if demo_dataset else "seeds",
             "step_budgets": budgets,
             "settings": {k: getattr(sweet_config, k) for k in ("device", "image_size", "expert_noise")}}
    previous, previous_curve, previous_dir = _previous_trials(store, task, reuse)
    reused, to_run = reusable_results(previous, seeds, lambda s: trial_plan(sweet_config, index_of[s]))
    context.log.info(f"{task}: {len(seeds)} seeds x {len(trials)} trials, {sweet_config.eval_workers} workers; "
                     f"{len(reused)} trial results reused from the last evaluation, "
                     f"{sum(map(len, to_run.values()))} to run")
    t0 = time.perf_counter()
    with store.write(ASSET, task, inputs=inputs, code_version=version_of(context)) as tmp:
        new = evaluate(
            task, sweet_config.image_size, {v: str(store.path(PREDICTOR, k)) for v, k in keys.items()},
            list(to_run), lambda s: to_run[s],
            planner_dirs=tuple(str(d) for d in planner_dirs(store)), device=sweet_config.device,
            planner_steps=None, workers=sweet_config.eval_workers,
            video_dir=tmp / "videos", expert_noise=sweet_config.expert_noise, log=context.log.info,
            demo_dataset=demo_dataset) if to_run else []
        for r in new:  # videos move with the artifact: store them relative to it
            if r.get("video"):
                r["video"] = str(r["video"]).replace(str(tmp) + "/", "")
        for r in reused:  # a reused trial's video comes along from the last version
            if r.get("video"):
                (tmp / r["video"]).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(previous_dir / r["video"], tmp / r["video"])
        results = merge_results(reused, new)
        table = success_table(results)
        (tmp / TRIALS_FILE).write_text(json.dumps(results, indent=1))
        (tmp / SUCCESS_TABLE_FILE).write_text(json.dumps(table, indent=1))
        (tmp / REUSE_FILE).write_text(json.dumps(reuse, indent=1, sort_keys=True))
        curve = success_curve(context, sweet_config, store, task, seeds, results, previous_curve, tmp)
        if curve:
            (tmp / SUCCESS_CURVE_FILE).write_text(json.dumps(curve, indent=1))
    seconds = time.perf_counter() - t0
    md = "| variant | target | mode | cues | trials | successes | success % (95% CI) | endpoint MSE (cm²) |\n" \
         "|---|---|---|---|---|---|---|---|\n" + "".join(
             f"| {r['variant']} | {r['target']} | {r['mode']} | {r['cues']} | {r['trials']} | {r['successes']} | "
             f"{100 * r['success_rate']:.1f} ({100 * r['ci_low']:.1f}-{100 * r['ci_high']:.1f}) | "
             f"{_cm2(r['endpoint_mse'])} |\n"
             for r in table)
    headline = {f"success_{r['variant']}_{r['target']}_{r['mode']}" + _cue_tag(r["cues"]):
                MetadataValue.float(round(r["success_rate"], 4)) for r in table}
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, task)),
        metadata={"seeds": len(seeds), "protocol": protocol, "step_budgets": str(budgets),
                  "trials": sum(r["trials"] for r in table),
                  "excluded_seeds": sum("excluded" in r for r in results), "reused_trials": len(reused),
                  "seconds": MetadataValue.float(round(seconds, 1)),
                  "seconds_per_trial": MetadataValue.float(round(sum(r.get("seconds", 0) for r in results)
                                                                 / max(1, len(results)), 2)),
                  "success_rates": MetadataValue.md(md), **headline, "inputs": MetadataValue.json(inputs),
                  "path": MetadataValue.path(str(store.path(ASSET, task)))},
    )
