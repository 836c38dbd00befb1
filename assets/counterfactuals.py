"""Stage 3b: counterfactual exemplars for the planner's exemplar bank (issue #19, the cue's colour).

Cue-aware retrieval picks, among the exemplars ending in the cue colour's gripper state, the one whose
gripper ends nearest the cue. A bank of demonstrations has one end state per subtask (a grasp always ends
closed), so a cue drawn in the other colour finds nothing of its colour and the plan ignores the colour.
Here a random subset of the task's training transitions is re-simulated from its source keyframe's state
with the arm driven to a displaced end point and ending in the *other* gripper state
(``sweet_pipeline.sim.counterfactual``), and the frame it reaches is rendered. The planner LoRA adds these
to its bank only, not to its training (trained on, they cost SSIM on every task: docs/BENCHMARKS.md); a cue
of the true colour never retrieves one, so every true-cue edit is unchanged."""

import json
import time
from collections import Counter

import numpy as np
from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset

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
CODE_VERSION = "counterfactual-exemplars-1"
PREVIEW = 4


@asset(
    name=ASSET, partitions_def=task_partitions, deps=[EPISODES, ANNOTATIONS], code_version=CODE_VERSION,
    pool=SIMULATION_POOL, retry_policy=renderer_retry_policy(), group_name="keyframes", kinds={"robosuite", "mujoco"},
    description="Exemplars for the planner's bank in the other gripper state: training transitions re-simulated "
    "from the source keyframe with the arm sent 6-28 px (at 128 px) off the true end and the gripper ending the "
    "other way, rendered, with the cue the arm really took. planner_counterfactual_exemplars per task (0 = "
    "none); none for recorded episodes (no simulator state).",
)
def counterfactual_exemplars(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    from sweet_pipeline.sim.counterfactual import CounterfactualConfig, counterfactual_triplets
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.tasks import get_task_spec

    task = context.partition_key
    sweet_config = sweet_config.reads(ASSET)
    inputs = store.input_versions([EPISODES, ANNOTATIONS], task)
    wanted = sweet_config.planner_counterfactual_exemplars
    episodes, annotations, meta = load_task_data(store, task)
    reason = None
    if not wanted:
        reason = "planner_counterfactual_exemplars = 0"
    elif not all(e.simulated for e in episodes) or camera_matrix_of(meta) is None:
        reason = f"recorded episodes ({meta.get('source_kind', 'recorded')} source) have no simulator state to re-run"
    summary: dict = {"exemplars": 0, "reason": reason}
    arrays = infos = None
    if reason is None:
        cfg = CounterfactualConfig(per_transition=1, flip_fraction=1.0, max_samples=wanted,
                                   seed=sweet_config.planner_seed)
        context.log.info(f"{task}: up to {wanted} counterfactual exemplars (other gripper state, displaced end), "
                         f"one per sampled transition of {sum(e.meta['split'] == 'train' for e in episodes)} "
                         "training episodes")
        sim = make_env(get_task_spec(task), meta["image_size"])
        started = time.perf_counter()
        try:
            arrays, infos = counterfactual_triplets(sim, episodes, annotations, camera_matrix_of(meta), cfg,
                                                    log=context.log.info)
        finally:
            sim.close()
        summary = {"exemplars": len(infos), "reason": None, "seconds": round(time.perf_counter() - started, 1),
                   "gripper_transitions": dict(Counter(i.gripper_transition for i in infos)),
                   "config": {k: getattr(cfg, k) for k in ("min_offset_px", "max_offset_px", "flip_fraction",
                                                           "max_samples", "seed")}}
        context.log.info(f"{task}: {len(infos)} counterfactual exemplars in {summary['seconds']} s")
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
                  "inputs": MetadataValue.json(inputs), "path": MetadataValue.path(str(store.path(ASSET, task))),
                  **preview},
    )
