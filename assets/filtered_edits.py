"""Stage 5: the quality filter over the planner's edits of the training transitions (the paper's four
tests). Candidates: the single-step edit of each real source keyframe (the paper's edited target) and
the keyframe of each training episode's successive plan (what the predictor sees at run time)."""

import json

from dagster import (
    AssetCheckResult,
    AssetCheckSeverity,
    AssetExecutionContext,
    DataVersion,
    MaterializeResult,
    MetadataValue,
    asset,
    asset_check,
)

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    ARROWS,
    EDITS,
    EPISODES,
    FILTER_FILE,
    FILTERED,
    PROBE,
    load_dataset_meta,
    load_edits,
    load_episodes,
    load_task_triplets,
    plan_episode_order,
)
from resources.metadata import preview_metadata, version_of
from resources.partitions import task_partitions
from sweet_pipeline.data.lerobot_io import camera_matrix_of
from sweet_pipeline.evaluation.edit_filter import (
    EDITED_GOAL_SOURCES,
    TESTS,
    apply_thresholds,
    candidate_edits,
    filter_summary,
    score_edits,
)
from sweet_pipeline.evaluation.probe import load_probe, probe_unavailable_reason, transition_truth
from sweet_pipeline.keyframes.arrows import keyframe_strip

CODE_VERSION = "filter-3"  # 3: not applicable (nothing kept) for recorded tasks
SOURCES = EDITED_GOAL_SOURCES


def _truth(store: ArtifactStore, task: str, infos):
    meta = load_dataset_meta(store, task)
    truth = transition_truth(load_episodes(store, task, with_images=False), infos, camera_matrix_of(meta),
                             meta["image_size"])
    return truth["end_points"], truth["start_points"], truth["end_closed"]


@asset(
    name=FILTERED, partitions_def=task_partitions, deps=[EDITS, ARROWS, EPISODES, PROBE], code_version=CODE_VERSION,
    group_name="predictor", kinds={"opencv", "pytorch"},
    description="The planner's edits of the training transitions (single-step edits with cue, and the keyframes "
    "of each episode's successive plan), scored on background distortion, object disappearance, robot "
    "inconsistency and wrong task state against the true keyframe; an edit is kept when it fails none. Scores, "
    "failures and thresholds are stored per edit.",
)
def filtered_edits(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(FILTERED)
    inputs = store.input_versions([EDITS, ARROWS, EPISODES, PROBE], task)
    arrays, infos = load_task_triplets(store, task)
    edits, edits_index = load_edits(store, task)
    plan_episodes = plan_episode_order(edits_index)
    train = [k for k, i in enumerate(infos) if i.split == "train"]  # held-out edits never become training data
    probe = load_probe(store.path(PROBE, task))
    th = sweet_config.edit_filter.build()
    if probe is None:  # recorded episodes: every test measures against simulated truth; none can run
        return _not_applicable(context, store, task, inputs, th, probe_unavailable_reason(store.path(PROBE, task)))
    end_pts, start_pts, closed = _truth(store, task, infos)
    candidates = {src: candidate_edits(edits, plan_episodes, infos, train, src) for src in SOURCES}
    scores, failures, per_source = {}, {}, {}
    for src, images in candidates.items():
        scores[src] = score_edits(images, arrays["source_frames"][train], arrays["target_frames"][train],
                                  end_pts[train], closed[train], probe, start_pts[train], th)
        failures[src] = apply_thresholds(scores[src], th)
        per_source[src] = filter_summary(failures[src])
        context.log.info(f"{task} {src}: {per_source[src]['passed']}/{per_source[src]['edits']} pass; failed per "
                         f"test {per_source[src]['failed']}")
    summary = filter_summary([f for src in SOURCES for f in failures[src]])
    per_step = {f"{src} k{m}": sum(not any(f.values()) for k, f in zip(train, failures[src]) if infos[k].step == m)
                for src in SOURCES for m in sorted({infos[k].step for k in train})}
    # the same tests on the true keyframes: how often the filter would reject the truth itself
    real_scores = score_edits(arrays["target_frames"][train], arrays["source_frames"][train],
                              arrays["target_frames"][train], end_pts[train], closed[train], probe,
                              start_pts[train], th)
    real_summary = filter_summary(apply_thresholds(real_scores, th))
    context.log.info(f"{task}: {summary['passed']}/{summary['edits']} edits pass; failed per test "
                     f"{summary['failed']}; true keyframes pass {real_summary['passed']}/{real_summary['edits']}")
    records = [{"triplet": k, "source": src, "episode_index": infos[k].episode_index, "step": infos[k].step,
                "passed": not any(f.values()), "failed_tests": [t for t in TESTS if f[t]], "scores": s}
               for src in SOURCES for k, s, f in zip(train, scores[src], failures[src])]
    with store.write(FILTERED, task, inputs=inputs, code_version=version_of(context)) as tmp:
        (tmp / FILTER_FILE).write_text(json.dumps({"thresholds": th.__dict__, "summary": summary,
                                                   "per_source": per_source, "passed_per_step": per_step,
                                                   "true_keyframes": real_summary, "edits": records}, indent=1))
        rejected = [r for r in records if not r["passed"]][:4]
        kept = [r for r in records if r["passed"]][:2]
        tiles, labels = [], []
        for r in kept + rejected:
            image = candidates[r["source"]][train.index(r["triplet"])]
            tiles += [image, arrays["target_frames"][r["triplet"]]]
            labels += ["kept" if r["passed"] else "x " + ",".join(t.split("_")[0][:6] for t in r["failed_tests"]),
                       f"true k{r['step']}"]
        preview = preview_metadata(keyframe_strip(tiles, labels), tmp / "preview.png") if tiles else {}
    return MaterializeResult(
        data_version=DataVersion(store.data_version(FILTERED, task)),
        metadata={"edits": summary["edits"], "passed": summary["passed"],
                  "pass_rate": MetadataValue.float(round(summary["pass_rate"], 4)),
                  **{f"failed_{t}": n for t, n in summary["failed"].items()},
                  **{f"passed_{src}": per_source[src]["passed"] for src in SOURCES},
                  "passed_per_step": MetadataValue.json(per_step),
                  "true_keyframe_pass_rate": MetadataValue.float(round(real_summary["pass_rate"], 4)),
                  "thresholds": MetadataValue.json(th.__dict__), "inputs": MetadataValue.json(inputs), **preview},
    )


def _not_applicable(context, store: ArtifactStore, task: str, inputs: dict, th, reason: str) -> MaterializeResult:
    """A recorded task: no edit is kept (Gen and Mix for it have no edited goals), and the artifact says why."""
    empty = filter_summary([])
    context.log.warning(f"{task}: edit filter not applicable, no edits kept ({reason})")
    with store.write(FILTERED, task, inputs=inputs, code_version=version_of(context)) as tmp:
        (tmp / FILTER_FILE).write_text(json.dumps({"thresholds": th.__dict__, "summary": empty, "per_source": {},
                                                   "passed_per_step": {}, "not_applicable": reason,
                                                   "true_keyframes": {**empty, "pass_rate": None}, "edits": []},
                                                  indent=1))
    return MaterializeResult(data_version=DataVersion(store.data_version(FILTERED, task)),
                             metadata={"edits": 0, "passed": 0, "not_applicable": reason,
                                       "inputs": MetadataValue.json(inputs)})


@asset_check(asset=FILTERED, description="The filter keeps most true keyframes (else its thresholds reject the "
             "truth, and Gen/Mix would train on whatever slips through by chance).")
def filter_keeps_true_keyframes(context, store: ArtifactStore) -> AssetCheckResult:
    rates = {}
    for task in task_partitions.get_partition_keys():
        path = store.path(FILTERED, task) / FILTER_FILE
        rate = json.loads(path.read_text())["true_keyframes"]["pass_rate"] if path.exists() else None
        if rate is not None:  # None: a recorded task, where the filter does not apply
            rates[task] = rate
    worst = min(rates.values()) if rates else 0.0
    return AssetCheckResult(passed=bool(rates) and worst >= 0.5, severity=AssetCheckSeverity.WARN,
                            metadata={"true_keyframe_pass_rate": MetadataValue.json(rates)})
