"""Stage 8b: closed-loop evaluation in robosuite: the paper's Table 2 for one task (predictor variant x
target type), plus the feedback-replanning mode, on held-out seeds. Partitioned by task x (variant, seed block):
each partition runs one predictor on one block of seeds, tracking the plans evaluation_plans made for them, so
the blocks and variants are separate steps an executor can spread; the report merges them."""

import json
import shutil
import time
import warnings

from dagster import (
    AssetDep,
    AssetExecutionContext,
    AssetsDefinition,
    DataVersion,
    DimensionPartitionMapping,
    Failure,
    IdentityPartitionMapping,
    MaterializeResult,
    MetadataValue,
    MultiPartitionMapping,
    MultiToSingleDimensionPartitionMapping,
    StaticPartitionMapping,
    asset,
)
from dagster._utils.warnings import BetaWarning

from assets.evaluation_plans import evaluation_seeds, plans_reuse_key
from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    BASE,
    CLOSED_LOOP,
    EPISODES,
    LORA,
    PLANS,
    PREDICTOR,
    SNAPSHOTS_DIR,
    SUCCESS_CURVE_FILE,
    SUCCESS_TABLE_FILE,
    TRIALS_FILE,
    planner_dirs,
    predictor_key,
    same_reuse,
    write_reuse,
)
from resources.metadata import renderer_retry_policy, version_of
from resources.partitions import CELL_DIMENSION, evaluation_cells, evaluation_partitions, parse_cell
from resources.pools import SIMULATION_POOL
from sweet_pipeline.evaluation.closed_loop import (
    TrialSpec,
    evaluate,
    load_seed_plans,
    merge_results,
    reusable_results,
)
from sweet_pipeline.evaluation.stats import success_table
from sweet_pipeline.predictor.configuration_goal_diffusion import VARIANTS
from sweet_pipeline.tasks import get_task_spec

ASSET = CLOSED_LOOP
CODE_VERSION = "closed-loop-7"  # 7: one variant x seed block per partition, plans from evaluation_plans
CURVE_TRIALS_FILE = "curve_trials.json"
DEFAULT_BLOCKS = 2  # the module-level asset's; build_definitions makes the profile's (SweetConfig.eval_blocks)


def trial_plan(sweet_config: SweetConfig, seed_index: int, variant: str | None = None) -> list[TrialSpec]:
    """The trials of the seed at ``seed_index`` of the evaluation (the first eval_videos write MP4s), for one
    ``variant`` (all when None): each tracks generated and real targets; Mix also with feedback replanning
    and with scene cues."""
    video = seed_index < sweet_config.eval_videos
    variants = VARIANTS if variant is None else (variant,)
    trials = [TrialSpec(v, t, "one-shot", video) for v in variants for t in ("generated", "real")]
    if "mix" in variants and sweet_config.eval_feedback:
        trials.append(TrialSpec("mix", "generated", "feedback", video))
    if "mix" in variants and sweet_config.eval_scene_cues:
        trials.append(TrialSpec("mix", "generated", "one-shot", video, cues="scene"))
    return trials


def _cue_tag(cues: str) -> str:
    return "" if cues == "expert" else f"_{cues}_cues"


def _count(n: int | None) -> str:
    return "-" if n is None else str(n)


def _cm2(value: float | None) -> str:
    return "" if value is None else f"{1e4 * value:.2f}"


def success_curve(context, sweet_config: SweetConfig, store: ArtifactStore, task: str, seeds: list[int],
                  final_results: list[dict], previous: list[dict], prepared: dict, out_dir) -> list[dict]:
    """Success of the Mix predictor's training snapshots (generated targets, one-shot) on ``seeds`` (this block's
    share of the first ``eval_curve_trials`` seeds); the last point is the final policy's trials on the same seeds.
    The snapshot trials go to ``out_dir``; those in ``previous`` (the last evaluation's, when it had the same
    inputs) are reused. Rows hold counts, so the report adds the blocks' rows up."""
    root = store.path(PREDICTOR, predictor_key(task, "mix")) / SNAPSHOTS_DIR
    if not seeds or not root.exists():
        return []
    snapshots = {p.name: str(p) for p in sorted(root.glob("step-*"))}
    reused, to_run = reusable_results(previous, seeds,
                                      lambda s: [TrialSpec(name, "generated", "one-shot") for name in snapshots])
    context.log.info(f"{task}: success curve: {len(snapshots)} Mix snapshots x {len(seeds)} seeds "
                     f"({len(reused)} trials reused from the last evaluation)")
    new = evaluate(task, sweet_config.image_size, snapshots, list(to_run), lambda s: to_run[s],
                   device=sweet_config.device, workers=sweet_config.eval_workers,
                   expert_noise=sweet_config.expert_noise, prepared=prepared) if to_run else []
    results = merge_results(reused, new)
    (out_dir / CURVE_TRIALS_FILE).write_text(json.dumps(results, indent=1))
    final = [r for r in final_results if r["seed"] in seeds and r.get("variant") == "mix"
             and r["target"] == "generated" and r["mode"] == "one-shot" and r.get("cues", "expert") == "expert"]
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


def _previous_trials(store: ArtifactStore, partition: str, reuse: dict):
    """The last evaluation's trial results and snapshot-curve trials, and its directory, when it depended on
    exactly ``reuse``; otherwise nothing to reuse."""
    root = store.path(ASSET, partition)
    if same_reuse(root, reuse):
        curve = root / CURVE_TRIALS_FILE
        return (json.loads((root / TRIALS_FILE).read_text()),
                json.loads(curve.read_text()) if curve.exists() else [], root.resolve())
    return [], [], root


def _deps(blocks: int) -> list[AssetDep]:
    """Partition by partition: the cell's own predictor (task, variant), the task's plans and episodes, and the
    planner (feedback replanning edits live)."""
    cells_of = {v: [c for c in evaluation_cells(blocks) if c.startswith(f"{v}@")] for v in VARIANTS}
    with warnings.catch_warnings():  # both mappings are "beta" in Dagster 1.13; what they map is plain
        warnings.simplefilter("ignore", BetaWarning)
        by_task = MultiToSingleDimensionPartitionMapping(partition_dimension_name="task")
        predictor = MultiPartitionMapping({
            "task": DimensionPartitionMapping("task", IdentityPartitionMapping()),
            "variant": DimensionPartitionMapping(CELL_DIMENSION, StaticPartitionMapping(cells_of))})
    return [AssetDep(PREDICTOR, partition_mapping=predictor), AssetDep(PLANS, partition_mapping=by_task),
            AssetDep(EPISODES, partition_mapping=by_task), AssetDep(LORA), AssetDep(BASE)]


def closed_loop_asset(blocks: int) -> AssetsDefinition:
    """The closed-loop asset over ``blocks`` seed blocks per (task, variant)."""

    @asset(
        retry_policy=renderer_retry_policy(), pool=SIMULATION_POOL,
        name=ASSET, partitions_def=evaluation_partitions(blocks), deps=_deps(blocks), code_version=CODE_VERSION,
        group_name="evaluation", kinds={"robosuite", "mujoco"},
        description="Closed-loop trials of one predictor variant (Real/Gen/Mix-trained) on one block of held-out "
        "seeds: it tracks generated (the seed's one-shot plan, from evaluation_plans) or real (expert keyframes of "
        "the same initial state) targets; Mix also with feedback replanning and scene cues. Success by the env's "
        "own check in the last subgoal, endpoint MSE for the others; MP4s of the first seeds' trials with the "
        "target keyframe beside the camera; Mix blocks also run the snapshot curve.",
    )
    def closed_loop_eval(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
        partition = context.partition_key
        task, variant, block = parse_cell(partition)
        sweet_config = sweet_config.reads(ASSET)
        all_seeds, protocol, demo_dataset = evaluation_seeds(sweet_config, store, task)
        seeds = all_seeds[sweet_config.block_slice(block)]
        index_of = {s: i for i, s in enumerate(all_seeds)}
        key = predictor_key(task, variant)
        inputs = {f"{PREDICTOR}[{key}]": store.data_version(PREDICTOR, key),
                  f"{PLANS}[{task}]": store.data_version(PLANS, task),
                  f"{EPISODES}[{task}]": store.data_version(EPISODES, task),  # robomimic trials start from its demos
                  BASE: store.data_version(BASE, None), LORA: store.data_version(LORA, None)}
        prepared = load_seed_plans(store.path(PLANS, task))
        missing = [s for s in seeds if s not in prepared]
        if missing:
            raise Failure(f"{partition}: {PLANS}[{task}] has no plans for seeds {missing[:5]}"
                          f"{' ...' if len(missing) > 5 else ''}; rematerialise it with this configuration")
        # Trials are seeded per seed: those the last evaluation of this partition ran with the same predictor,
        # plans (what they were made from, not their data version, which changes with every added seed), planner,
        # trial settings and code are reused, so more trials or a cell added to the plan run only what is new.
        budgets = list(get_task_spec(task).step_budgets(scripted=demo_dataset is None))
        reuse = {"code_version": CODE_VERSION, "protocol": "robomimic" if demo_dataset else "seeds",
                 "inputs": {k: v for k, v in inputs.items() if not k.startswith(PLANS)},
                 "plans": plans_reuse_key(store, task), "step_budgets": budgets,
                 "settings": {k: getattr(sweet_config, k) for k in ("device", "image_size", "expert_noise")}}
        previous, previous_curve, previous_dir = _previous_trials(store, partition, reuse)
        reused, to_run = reusable_results(previous, seeds, lambda s: trial_plan(sweet_config, index_of[s], variant))
        n_trials = len(trial_plan(sweet_config, 0, variant))
        context.log.info(f"{partition}: seeds {seeds[0] if seeds else '-'}..{seeds[-1] if seeds else '-'} "
                         f"({len(seeds)}) x {n_trials} trials, {sweet_config.eval_workers} workers; {len(reused)} "
                         f"trial results reused from the last evaluation, {sum(map(len, to_run.values()))} to run")
        feedback = any(t.mode == "feedback" for ts in to_run.values() for t in ts)
        t0 = time.perf_counter()
        with store.write(ASSET, partition, inputs=inputs, code_version=version_of(context)) as tmp:
            new = evaluate(
                task, sweet_config.image_size, {variant: str(store.path(PREDICTOR, key))}, list(to_run),
                lambda s: to_run[s],
                # only feedback replanning edits during a trial; the one-shot plans come from evaluation_plans
                planner_dirs=tuple(str(d) for d in planner_dirs(store)) if feedback else None,
                device=sweet_config.device, planner_steps=None, workers=sweet_config.eval_workers,
                video_dir=tmp / "videos", expert_noise=sweet_config.expert_noise, log=context.log.info,
                demo_dataset=demo_dataset, prepared=prepared) if to_run else []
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
            write_reuse(tmp, reuse)
            curve_seeds = [s for s in seeds if index_of[s] < sweet_config.eval_curve_trials]
            curve = success_curve(context, sweet_config, store, task, curve_seeds, results, previous_curve,
                                  prepared, tmp) if variant == "mix" else []
            if curve:
                (tmp / SUCCESS_CURVE_FILE).write_text(json.dumps(curve, indent=1))
        seconds = time.perf_counter() - t0
        md = "| variant | target | mode | cues | trials | successes | success % (95% CI) | endpoint MSE (cm²) | " \
             "failed: never lifted / after a lift |\n|---|---|---|---|---|---|---|---|---|\n" + "".join(
                 f"| {r['variant']} | {r['target']} | {r['mode']} | {r['cues']} | {r['trials']} | {r['successes']} | "
                 f"{100 * r['success_rate']:.1f} ({100 * r['ci_low']:.1f}-{100 * r['ci_high']:.1f}) | "
                 f"{_cm2(r['endpoint_mse'])} | {_count(r.get('failed_never_lifted'))} / "
                 f"{_count(r.get('failed_after_lift'))} |\n"
                 for r in table)
        headline = {f"success_{r['variant']}_{r['target']}_{r['mode']}" + _cue_tag(r["cues"]):
                    MetadataValue.float(round(r["success_rate"], 4)) for r in table}
        return MaterializeResult(
            data_version=DataVersion(store.data_version(ASSET, partition)),
            metadata={"seeds": len(seeds), "seed_block": f"{block} of {sweet_config.eval_blocks()}",
                      "protocol": protocol, "step_budgets": str(budgets),
                      "trials": sum(r["trials"] for r in table),
                      "excluded_seeds": sum("excluded" in r for r in results), "reused_trials": len(reused),
                      "seconds": MetadataValue.float(round(seconds, 1)),
                      "seconds_per_trial": MetadataValue.float(round(sum(r.get("seconds", 0) for r in results)
                                                                     / max(1, len(results)), 2)),
                      "success_rates": MetadataValue.md(md), **headline, "inputs": MetadataValue.json(inputs),
                      "path": MetadataValue.path(str(store.path(ASSET, partition)))},
        )

    return closed_loop_eval


closed_loop_eval = closed_loop_asset(DEFAULT_BLOCKS)
