"""Stage 9: the evaluation report: one HTML page a person reads in a browser, and report.json with the
same numbers, at $SWEET_HOME/reports/<run id>/ (and reports/latest). Reads its declared inputs only
(``declared_inputs``: every task's planner-stage artifacts, the profile's predictor tasks' predictors
and closed-loop tables, the shared models) and refuses to run while any is missing: Table 1 from the
video baseline, Table 2 from the closed-loop evaluation, cost, filter statistics, pictures, and the
lineage of every number."""

import json
import time
from pathlib import Path

import numpy as np
from dagster import (
    AssetExecutionContext,
    AssetKey,
    AssetRecordsFilter,
    DataVersion,
    Failure,
    MaterializeResult,
    MetadataValue,
    asset,
)

from resources import ArtifactStore, SweetConfig
from resources.artifact_store import MANIFEST
from resources.artifacts import (
    ANNOTATIONS,
    ARROWS,
    BASE,
    CLOSED_LOOP,
    CUE_CONTROL,
    CUE_CONTROL_FILE,
    EDITS,
    EPISODES,
    FILTER_FILE,
    LATENCY_FILE,
    LORA,
    METRICS_FILE,
    MIXED,
    PLANS,
    PREDICTOR,
    PROBE,
    REPLAY,
    REPORT,
    SUCCESS_CURVE_FILE,
    TRAINING_FILE,
    TRIALS_FILE,
    VIDEO,
    VIDEO_FILE,
    VIDEO_INDEX_FILE,
    VIDEO_MODEL,
    load_episodes,
    load_task_annotations,
    predictor_key,
)
from resources.artifacts import FILTERED as FILTER
from resources.metadata import version_of
from resources.partitions import cell_key
from sweet_pipeline.backends import BACKEND_FILE
from sweet_pipeline.evaluation.replay_baseline import REPLAY_MODE
from sweet_pipeline.evaluation.report import (
    Figure,
    ReportContent,
    bar_plot,
    curve_plot,
    line_plot,
    png_bytes,
    video_to_webp,
    write_report,
)
from sweet_pipeline.evaluation.stats import success_table, wilson_interval
from sweet_pipeline.keyframes.arrows import draw_transition, keyframe_strip
from sweet_pipeline.predictor.configuration_goal_diffusion import VARIANTS
from sweet_pipeline.tasks import TASK_NAMES

ASSET = REPORT
CODE_VERSION = "report-6"  # 6: Table 2 with the nearest-demo replay baseline; 5: merged over seed blocks
PER_TASK = [EPISODES, ANNOTATIONS, ARROWS, PROBE, EDITS, CUE_CONTROL, VIDEO, FILTER, MIXED]
SHARED = [BASE, LORA, VIDEO_MODEL]


def _backend_name(store: ArtifactStore, name: str) -> str:
    """The backend that wrote a model artifact (its backend.json)."""
    return json.loads((store.path(name, None) / BACKEND_FILE).read_text())["backend"]


def _key(name: str, partition: str | None) -> str:
    return f"{name}[{partition}]" if partition else name


def _materialised(store: ArtifactStore, name: str, partition: str | None) -> bool:
    return (store.path(name, partition) / MANIFEST).exists()


def closed_loop_partitions(task: str, blocks: int, variant: str | None = None) -> list[str]:
    """The closed-loop partitions of ``task`` (of one ``variant``, else all), every seed block."""
    return [cell_key(task, v, b) for v in ([variant] if variant else VARIANTS) for b in range(blocks)]


def declared_inputs(predictor_tasks: list[str], blocks: int = 1) -> list[tuple[str, str | None]]:
    """(asset, partition) of everything the report reads: the planner-stage artifacts of every task, the
    shared models, and the predictors, evaluation plans and closed-loop tables (every variant x seed block) of
    the profile's predictor tasks."""
    return ([(n, t) for n in PER_TASK for t in TASK_NAMES] + [(n, None) for n in SHARED]
            + [(PREDICTOR, predictor_key(t, v)) for t in predictor_tasks for v in VARIANTS]
            + [(PLANS, t) for t in predictor_tasks] + [(REPLAY, t) for t in predictor_tasks]
            + [(CLOSED_LOOP, c) for t in predictor_tasks for c in closed_loop_partitions(t, blocks)])


def closed_loop_trials(store: ArtifactStore, task: str, blocks: int, name: str = TRIALS_FILE) -> list[dict]:
    """Every trial of ``task``'s closed loop, merged over its partitions; each carries ``_partition`` (where its
    video lies)."""
    trials = []
    for partition in closed_loop_partitions(task, blocks):
        path = store.path(CLOSED_LOOP, partition) / name
        if path.exists():
            trials += [{**t, "_partition": partition} for t in json.loads(path.read_text())]
    return trials


def merged_success_rows(trials: list[dict], task: str, blocks: int) -> list[dict]:
    """Table 2's rows of ``task`` from its ``trials`` over every seed block (``closed_loop_trials``), each with
    the partitions it came from."""
    rows = success_table(trials)
    return [{**r, "source": [_key(CLOSED_LOOP, p) for p in closed_loop_partitions(task, blocks, r["variant"])]}
            for r in rows]


def merged_curve(store: ArtifactStore, task: str, blocks: int) -> list[dict]:
    """The success-vs-training-step curve over the Mix blocks: successes and trials added up per step."""
    by_step: dict[int, list[int]] = {}
    for partition in closed_loop_partitions(task, blocks, "mix"):
        path = store.path(CLOSED_LOOP, partition) / SUCCESS_CURVE_FILE
        for row in json.loads(path.read_text()) if path.exists() else []:
            counts = by_step.setdefault(row["step"], [0, 0])
            counts[0] += row["successes"]
            counts[1] += row["trials"]
    curve = []
    for step, (k, n) in sorted(by_step.items()):
        lo, hi = wilson_interval(k, n)
        curve.append({"step": step, "trials": n, "successes": k, "success_rate": k / n, "ci_low": lo, "ci_high": hi})
    return curve


def _require_inputs(store: ArtifactStore, predictor_tasks: list[str], blocks: int) -> None:
    missing = [_key(n, p) for n, p in declared_inputs(predictor_tasks, blocks) if not _materialised(store, n, p)]
    if missing:
        raise Failure(description=f"the report reads {len(declared_inputs(predictor_tasks, blocks))} declared "
                      f"inputs and "
                      f"{len(missing)} were never materialised: {', '.join(missing[:8])}"
                      f"{' ...' if len(missing) > 8 else ''}; run `make run` (or python -m assets.main for the "
                      "missing stages) first")


def _lineage(context: AssetExecutionContext, store: ArtifactStore, predictor_tasks: list[str],
             blocks: int) -> dict[str, dict]:
    """asset key -> data version, code version, inputs (from the store's manifests) and the Dagster run
    that materialised it (from the instance's event log), for every declared input."""
    lineage = {}
    for name, partition in declared_inputs(predictor_tasks, blocks):
        manifest = store.manifest(name, partition)
        run_id = None
        try:
            records = context.instance.fetch_materializations(
                AssetRecordsFilter(asset_key=AssetKey(name), asset_partitions=[partition] if partition else None),
                limit=1).records
            run_id = records[0].run_id if records else None
        except Exception as exc:  # an instance without this asset's history: say so, keep the versions
            context.log.warning(f"no run id for {_key(name, partition)}: {exc}")
        lineage[_key(name, partition)] = {
            "data_version": manifest.get("data_version"), "code_version": manifest.get("code_version"),
            "run_id": run_id, "inputs": manifest.get("inputs", {}),
            "created": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(manifest.get("created_unix", 0)))}
    return lineage


def _keyframe_rows(store: ArtifactStore) -> list[dict]:
    rows = []
    for task in TASK_NAMES:
        # the video baseline's rows hold every method measured in one run (the planner's included)
        for r in json.loads((store.path(VIDEO, task) / METRICS_FILE).read_text()):
            rows.append({"dataset": f"robomimic-{task}", "split": r.get("split", "heldout"),
                         "method": r["method"], "mse": r["mse"], "psnr": r["psnr"], "ssim": r["ssim"],
                         "lpips": r.get("lpips"), "lpips_unavailable": r.get("lpips_unavailable"),
                         "task_state_error": r.get("task_state_error"),
                         "gripper_state_agreement": r.get("gripper_state_agreement"), "n": r.get("n"),
                         "source": _key(VIDEO, task)})
    return rows


def _plan_strips(store: ArtifactStore, task: str, max_episodes: int = 2) -> list[Figure]:
    """Ground truth vs planner vs video baseline keyframes (with the cues) for held-out episodes."""
    from safetensors.numpy import load_file

    if not _materialised(store, VIDEO, task):
        return []
    index = json.loads((store.path(VIDEO, task) / VIDEO_INDEX_FILE).read_text())
    arrays = load_file(str(store.path(VIDEO, task) / VIDEO_FILE))
    episodes = {e.meta["episode_index"]: e for e in load_episodes(store, task)}
    annotations = load_task_annotations(store, task)
    editor, video = _backend_name(store, BASE), _backend_name(store, VIDEO_MODEL)
    by_index = {a.episode_index: a for a in annotations}
    figures = []
    for j, episode_index in enumerate(index["plan_episodes"][:max_episodes]):
        ep, ann = episodes[episode_index], by_index[episode_index]
        truth = [ep.images[k] for k in ann.keyframe_indices]
        cues = [ep.images[0]] + [draw_transition(ep.images[tr.start_frame], tr) for tr in ann.transitions]
        n = len(truth)
        rows = [keyframe_strip(cues, ["o0"] + [f"cue {m + 1}" for m in range(n - 1)]),
                keyframe_strip(truth, [f"truth k{m}" for m in range(n)]),
                keyframe_strip(list(arrays["editor_plans"][j]), [f"{editor} k{m}" for m in range(n)]),
                keyframe_strip(list(arrays["plans"][j]), [f"{video} k{m}" for m in range(n)])]
        figures.append(Figure(f"{task}: held-out episode {episode_index}", png_bytes(np.concatenate(rows, 0)),
                              caption="rows: the cue drawn on each true source keyframe; true keyframes; the "
                              "planner's successive plan; the video baseline's plan (last frame of each clip)"))
    return figures


def _rollout_figures(store: ArtifactStore, task: str, trials: list[dict]) -> list[Figure]:
    figures, seen = [], set()
    for trial in trials:
        cell = (trial["variant"], trial["target"], trial["mode"], trial.get("cues", "expert"))
        if not trial.get("video") or cell in seen:
            continue
        seen.add(cell)
        webp = video_to_webp(store.path(CLOSED_LOOP, trial["_partition"]) / trial["video"])
        outcome = "success" if trial["success"] else "failure"
        cues = "" if cell[3] == "expert" else f", {cell[3]} cues"
        figures.append(Figure(f"{task} seed {trial['seed']}: {cell[0]}-trained, {cell[1]} targets, {cell[2]}{cues}",
                              webp, mime="image/webp", section="rollouts",
                              caption=f"{outcome}; left: agentview camera, right: current target keyframe"))
    return figures


def _loss_curves(store: ArtifactStore, predictor_tasks: list[str]) -> list[Figure]:
    figures = []
    editors = {}
    editor = _backend_name(store, BASE)
    video = _backend_name(store, VIDEO_MODEL)
    for name, label in ((BASE, f"{editor} base"), (LORA, f"{editor} LoRA"), (VIDEO_MODEL, video)):
        losses = json.loads((store.path(name, None) / TRAINING_FILE).read_text())["losses"]
        if losses:  # a pretrained base (flux-kontext) has none
            editors[label] = losses
    if editors:
        figures.append(Figure("editor and video-baseline training loss", line_plot(editors, "training loss (x0 MSE)",
                                                                                   "step", "loss"), section="plots"))
    for task in predictor_tasks:
        curves = {v: json.loads((store.path(PREDICTOR, predictor_key(task, v)) / TRAINING_FILE).read_text())["losses"]
                  for v in VARIANTS}
        if curves:
            figures.append(Figure(f"{task}: predictor training loss", line_plot(curves, f"{task} predictor loss",
                                                                                "step", "loss"), section="plots"))
    return figures


def _success_figures(store: ArtifactStore, success_rows: list[dict], predictor_tasks: list[str],
                     blocks: int) -> list[Figure]:
    figures = []
    for task in predictor_tasks:
        rows = [r for r in success_rows if r["task"] == task]
        if rows:
            figures.append(Figure(f"{task}: success rate (95% Wilson CI)", bar_plot(rows, f"{task} closed loop"),
                                  section="plots"))
        curve = merged_curve(store, task, blocks)
        if curve:
            steps = [c["step"] for c in curve]
            figures.append(Figure(
                f"{task}: success vs training step (Mix-trained, generated targets, {curve[0]['trials']} seeds each)",
                curve_plot(steps, [100 * c["success_rate"] for c in curve],
                            [(100 * c["ci_low"], 100 * c["ci_high"]) for c in curve]), section="plots"))
    return figures


def _cost_rows(store: ArtifactStore, predictor_tasks: list[str], blocks: int,
               trials_of: dict[str, list[dict]]) -> list[dict]:
    rows = []
    editor = _backend_name(store, BASE)
    for name, what in ((BASE, f"{editor} base training"), (LORA, f"{editor} LoRA training"),
                       (VIDEO_MODEL, f"{_backend_name(store, VIDEO_MODEL)} training")):
        summary = json.loads((store.path(name, None) / TRAINING_FILE).read_text())
        rows.append({"what": f"{what} ({summary.get('steps_done', len(summary['losses']))} steps)",
                     "value": float(summary.get("total_seconds", summary["seconds"])), "unit": "s",
                     "source": name})
    for task in predictor_tasks:
        for v in VARIANTS:
            key = predictor_key(task, v)
            summary = json.loads((store.path(PREDICTOR, key) / TRAINING_FILE).read_text())
            rows.append({"what": f"{task} {v} predictor training ({len(summary['losses'])} steps)",
                         "value": float(summary["seconds"]), "unit": "s", "source": _key(PREDICTOR, key)})
        trials = [t for t in trials_of[task] if "seconds" in t]
        if trials:
            rows.append({"what": f"{task} closed-loop trial (mean of {len(trials)})",
                         "value": float(np.mean([t["seconds"] for t in trials])), "unit": "s per trial",
                         "source": [_key(CLOSED_LOOP, p) for p in closed_loop_partitions(task, blocks)]})
    return rows


@asset(
    # what declared_inputs() reads, no more
    name=ASSET, deps=[*PER_TASK, *SHARED, PREDICTOR, PLANS, REPLAY, CLOSED_LOOP],
    code_version=CODE_VERSION,
    group_name="evaluation", kinds={"html"},
    description="The evaluation report: Table 1 (keyframe metrics: video baseline, planner with/without cue, "
    "identity, nearest keyframe), Table 2 (success with Wilson CIs), cost, filter statistics, plan strips, rollout "
    "animations, training and success plots, and the lineage (data/code versions, Dagster run) of every number. "
    "Written to $SWEET_HOME/reports/<run id>/report.{html,json} and reports/latest.",
)
def evaluation_report(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    sweet_config = sweet_config.reads(ASSET)
    predictor_tasks = list(sweet_config.predictor_tasks)
    blocks = sweet_config.eval_blocks()
    _require_inputs(store, predictor_tasks, blocks)
    keyframe_rows = _keyframe_rows(store)
    success_rows, latency_rows, filter_rows = [], [], []
    trials_of = {task: closed_loop_trials(store, task, blocks) for task in predictor_tasks}  # read once
    for task in predictor_tasks:
        success_rows += merged_success_rows(trials_of[task], task, blocks)
        replays = json.loads((store.path(REPLAY, task) / TRIALS_FILE).read_text())
        success_rows += [{**r, "source": [_key(REPLAY, task)]} for r in success_table(replays)]
    for task in TASK_NAMES:
        latency_rows += [{**r, "source": _key(VIDEO, task)}
                         for r in json.loads((store.path(VIDEO, task) / LATENCY_FILE).read_text())]
        f = json.loads((store.path(FILTER, task) / FILTER_FILE).read_text())
        # one row per candidate source (single-step edits, plan keyframes) when the filter has them
        for name, summary in (f.get("per_source") or {"": f["summary"]}).items():
            filter_rows.append({"task": f"{task} {name.replace('_', '-')}".strip(), **summary,
                                "true_keyframes_passed": f["true_keyframes"]["passed"],
                                "thresholds": f["thresholds"], "source": _key(FILTER, task)})
    controllability = [{"task": task, **json.loads((store.path(CUE_CONTROL, task) / CUE_CONTROL_FILE).read_text()),
                        "source": _key(CUE_CONTROL, task)} for task in TASK_NAMES]
    figures = []
    for task in TASK_NAMES:
        figures += _plan_strips(store, task)
    for task in predictor_tasks:
        figures += _rollout_figures(store, task, trials_of[task])
    figures += _loss_curves(store, predictor_tasks) + _success_figures(store, success_rows, predictor_tasks, blocks)
    notes = [f"Tasks without a closed-loop evaluation in this profile: "
             f"{', '.join(t for t in TASK_NAMES if t not in sweet_config.predictor_tasks) or 'none'}."]
    content = ReportContent(
        run_id=context.run_id, profile=sweet_config.profile,
        created=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), keyframe_metrics=keyframe_rows,
        success_rates=success_rows, latency=latency_rows, filter_stats=filter_rows,
        lineage=_lineage(context, store, predictor_tasks, blocks),
        cost=_cost_rows(store, predictor_tasks, blocks, trials_of), notes=notes,
        controllability=controllability)
    report_dir = write_report(Path(store.root), content, figures)
    inputs = {k: v["data_version"] for k, v in content.lineage.items()}
    with store.write(ASSET, None, inputs=inputs, code_version=version_of(context)) as tmp:
        (tmp / "report.json").write_text((report_dir / "report.json").read_text())
        (tmp / "report.html").write_text((report_dir / "report.html").read_text())
    context.log.info(f"report: {report_dir / 'report.html'} ({len(figures)} pictures)")
    headline = {}
    for r in success_rows:
        if r.get("mode") == "one-shot" and r.get("cues", "expert") == "expert":
            headline[f"success_{r['task']}_{r['variant']}_{r['target']}"] = MetadataValue.float(
                round(r["success_rate"], 4))
        elif r.get("mode") == REPLAY_MODE:
            headline[f"success_{r['task']}_nearest_demo_replay"] = MetadataValue.float(round(r["success_rate"], 4))
    models = {_backend_name(store, BASE), _backend_name(store, VIDEO_MODEL)}
    for r in keyframe_rows:
        if r["method"] in {f"{m}+arrow" for m in models}:
            headline[f"ssim_{r['dataset']}_{r['method'].split('+')[0]}"] = MetadataValue.float(round(r["ssim"], 4))
    for r in latency_rows:
        headline[f"seconds_per_plan_{r['task']}_{r['method']}"] = MetadataValue.float(round(r["seconds_per_plan"], 3))
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, None)),
        metadata={"report": MetadataValue.path(str(report_dir / "report.html")),
                  "report_json": MetadataValue.path(str(report_dir / "report.json")),
                  "latest": MetadataValue.path(str(Path(store.root) / "reports" / "latest" / "report.html")),
                  "pictures": len(figures), "keyframe_rows": len(keyframe_rows), "success_rows": len(success_rows),
                  **headline},
    )
