"""Stage 3b: counterfactual exemplars for the planner's exemplar bank (issue #19: the cue steers the plan).

Cue-aware retrieval picks, among the exemplars ending in the cue colour's gripper state, the one whose
gripper ends nearest the cue's end point, and the edit keeps that exemplar's arm. A bank of demonstrations
alone has two gaps:

- one end state per subtask (a grasp always ends closed), so a cue drawn in the other colour finds nothing
  of its colour and the plan ignores the colour;
- few end points (one per training episode and subtask), so a cue pointing between them gets the nearest
  one: the bank's spacing is the floor of the cue-following error.

Here a random subset of the task's training transitions is re-simulated from its source keyframe's state
with the arm driven to a displaced end point (``sweet_pipeline.sim.counterfactual``), ending in the *other*
gripper state (``planner_counterfactual_exemplars``) or in the demonstration's own
(``planner_displaced_exemplars``), and the frame it reaches is rendered. The planner LoRA adds these to its
bank only, not to its training (trained on, they cost SSIM on every task: docs/BENCHMARKS.md). A cue of the
true colour never retrieves an other-state exemplar; it may retrieve a same-state one that ends nearer its
end point than any demonstration does."""

import json
import time
from collections import Counter

import numpy as np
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
    ANNOTATIONS,
    COUNTERFACTUALS,
    COUNTERFACTUALS_FILE,
    EPISODES,
    camera_matrix_of,
    load_task_data,
)
from resources.metadata import preview_metadata, renderer_retry_policy, version_of
from resources.partitions import task_partitions
from resources.pools import SIMULATION_POOL
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.keyframes.triplets import save_triplets

ASSET = COUNTERFACTUALS
# 4: carries lift over the walls; the end gripper state is commanded even where the arm stalls
# 5: displaced ends stay 6 px inside the frame (a gripper past the edge is cut off); samples that end there drop
CODE_VERSION = "counterfactual-exemplars-5"
PREVIEW = 4


@asset(
    name=ASSET, partitions_def=task_partitions, deps=[EPISODES, ANNOTATIONS], code_version=CODE_VERSION,
    pool=SIMULATION_POOL, retry_policy=renderer_retry_policy(), group_name="keyframes", kinds={"robosuite", "mujoco"},
    description="Exemplars for the planner's bank: training transitions re-simulated from the source keyframe with "
    "the arm sent off the true end and rendered, with the cue the arm really took: "
    "planner_counterfactual_exemplars per task ending in the other gripper state (6-28 px off, at 128 px) and "
    "planner_displaced_exemplars in the demonstration's own state (2-28 px off); none for recorded episodes (no "
    "simulator state).",
)
def counterfactual_exemplars(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    from sweet_pipeline.evaluation.probe import CLOSED_WIDTH
    from sweet_pipeline.sim.counterfactual import (
        CounterfactualConfig,
        counterfactual_triplets,
        label_agreement,
        training_transitions,
    )
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    task = context.partition_key
    sweet_config = sweet_config.reads(ASSET)
    inputs = store.input_versions([EPISODES, ANNOTATIONS], task)
    flips = sweet_config.planner_counterfactual_exemplars
    displaced = sweet_config.planner_displaced_exemplars.get(task, 0)
    episodes, annotations, meta = load_task_data(store, task)
    reason = None
    if not flips and not displaced:
        reason = f"planner_counterfactual_exemplars = 0 and no planner_displaced_exemplars for {task}"
    elif not all(e.simulated for e in episodes) or camera_matrix_of(meta) is None:
        reason = f"recorded episodes ({meta.get('source_kind', 'recorded')} source) have no simulator state to re-run"
    summary: dict = {"exemplars": 0, "reason": reason}
    arrays = infos = None
    if reason is None:
        transitions = len(training_transitions(episodes, annotations))
        # (label, count, flip fraction, smallest offset px, seed): the other gripper state 6-28 px off the true end
        # (a flipped exemplar right at the true end would show the other state where the demo shows this one);
        # the same state 2-28 px off, filling the workspace between the demonstrations' own ends
        sets = [s for s in (("other_state", flips, 1.0, 6.0, sweet_config.planner_seed),
                            ("same_state", displaced, 0.0, 2.0, sweet_config.planner_seed + 1)) if s[1]]
        context.log.info(f"{task}: {flips} counterfactual exemplars (other gripper state) and {displaced} displaced "
                         f"ones (same state), drawn from {transitions} training transitions")
        sim = make_env(get_task_spec(task), meta["image_size"])
        started = time.perf_counter()
        parts, configs, counts, agreement = [], [], {"other_state": 0, "same_state": 0}, {}
        dropped: dict[str, int] = {}  # samples whose gripper would end at the frame's edge
        try:
            for label, n, flip, low, seed in sets:
                # more than the task has transitions: several samples of each (math.ceil of the ratio)
                cfg = CounterfactualConfig(per_transition=max(1, -(-n // max(transitions, 1))), flip_fraction=flip,
                                           min_offset_px=low, max_samples=n, seed=seed)
                parts.append(counterfactual_triplets(sim, episodes, annotations, camera_matrix_of(meta), cfg,
                                                     log=context.log.info))
                counts[label] = len(parts[-1][1])
                dropped[label] = min(n, cfg.per_transition * transitions) - counts[label]
                # a frame showing the other state from its label teaches the probe and the bank the wrong
                # colour: 14 of 24 Can frames did before the end state was commanded on a stall
                agreement[label] = label_agreement(parts[-1][0], CLOSED_WIDTH)
                configs.append({k: getattr(cfg, k) for k in ("per_transition", "min_offset_px", "max_offset_px",
                                                             "border_px", "flip_fraction", "max_samples", "seed")})
        finally:
            sim.close()
        arrays = {k: np.concatenate([a[k] for a, _ in parts]) for k in parts[0][0]}
        infos = [i for _, part in parts for i in part]
        summary = {"exemplars": len(infos), **counts, "reason": None,
                   "seconds": round(time.perf_counter() - started, 1),
                   "gripper_transitions": dict(Counter(i.gripper_transition for i in infos)), "configs": configs,
                   "label_agreement": agreement, "closed_width": CLOSED_WIDTH,
                   "dropped_at_frame_edge": dropped}
        showing = sum(a["showing_their_label"] for a in agreement.values())
        summary["showing_their_label"] = showing
        context.log.info(f"{task}: {len(infos)} counterfactual exemplars ({summary['other_state']} other state, "
                         f"{summary['same_state']} same state) in {summary['seconds']} s; {showing}/{len(infos)} "
                         f"show the gripper state their label says")
    else:
        context.log.info(f"{task}: no counterfactual exemplars: {reason}")
    with store.write(ASSET, task, inputs=inputs, code_version=version_of(context)) as tmp:
        preview = {}
        if infos:
            save_triplets(tmp, arrays, infos)
            tiles, labels = [], []
            for k in np.linspace(0, len(infos) - 1, min(PREVIEW, len(infos))).astype(int):
                tiles += [arrays["arrow_frames"][k], arrays["target_frames"][k]]
                labels += [f"cue {infos[k].gripper_transition}", f"k{infos[k].step} reached"]
            preview = preview_metadata(keyframe_strip(tiles, labels), tmp / "preview.png")
        (tmp / COUNTERFACTUALS_FILE).write_text(json.dumps(summary, indent=1))
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, task)),
        metadata={"exemplars": summary["exemplars"], **({"reason": reason} if reason else {}),
                  **{k: summary[k] for k in ("other_state", "same_state", "showing_their_label") if k in summary},
                  "inputs": MetadataValue.json(inputs), "path": MetadataValue.path(str(store.path(ASSET, task))),
                  **preview},
    )


@asset_check(asset=ASSET, description="Counterfactual frames show the gripper state their label and cue colour say "
             "(finger opening from the simulator): a frame showing the other one teaches the probe and the bank the "
             "wrong colour. Warns under 80 % on any task.")
def counterfactual_frames_show_their_label(context, store: ArtifactStore) -> AssetCheckResult:
    shares, not_recorded = {}, []
    for task in task_partitions.get_partition_keys():
        path = store.path(ASSET, task) / COUNTERFACTUALS_FILE
        summary = json.loads(path.read_text()) if path.exists() else {}
        if not summary.get("exemplars"):
            continue  # none drawn (recorded episodes, or switched off): nothing to check
        if "showing_their_label" not in summary:
            not_recorded.append(task)  # written before counterfactual-exemplars recorded the finger opening
            continue
        shares[task] = round(summary["showing_their_label"] / summary["exemplars"], 3)
    return AssetCheckResult(passed=bool(shares) and min(shares.values()) >= 0.8, severity=AssetCheckSeverity.WARN,
                            metadata={"share_showing_their_label": MetadataValue.json(shares),
                                      "not_recorded": MetadataValue.json(not_recorded)})
