"""Stage 5b: does the cue steer the plan? The controllability rows of the materialised planner on each
task's held-out transitions (``sweet_pipeline.evaluation.cue_control``): moved cue end points, the
gripper read from the edits by the task-state probe, against language only and retrieval; and whether
the moved object appears once in the held-out episodes' successive plans (edited_targets' plans)."""

import json
import time

from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    ARROWS,
    CUE_CONTROL,
    CUE_CONTROL_FILE,
    EDITS,
    EPISODES,
    LORA,
    PROBE,
    held_out_plan_objects,
    load_held_out,
    planner_dirs,
    probe_resolution,
)
from resources.metadata import preview_metadata, version_of
from resources.partitions import task_partitions
from resources.pools import INFERENCE_POOL
from sweet_pipeline.backends import load_planner
from sweet_pipeline.evaluation.cue_control import task_controllability

# 2: the probe's open/closed agreement on real frames; 3: object presence in the held-out plans; 4: the probe's
# error on held-back displaced-arm frames; 5: the cue-retrieved keyframe's distance split into the bank's gap and the
# probe's error
CODE_VERSION = "cue-control-5"
OFFSETS_PX = (8, 16, 24)  # at 128 px; task_controllability scales them to the frames' side
DIRECTIONS = 8
MARGIN_PX = 4.0


@asset(
    name=CUE_CONTROL, pool=INFERENCE_POOL, partitions_def=task_partitions, deps=[LORA, ARROWS, EPISODES, PROBE, EDITS],
    code_version=CODE_VERSION, group_name="planner", kinds={"pytorch"},
    description="Controllability of the planner on held-out transitions: each cue's end point moved by 8/16/24 px "
    "(at 128 px) in 8 directions inside where the same subtask's training keyframes end; the gripper read from "
    "each edit by the task-state probe; cue-following error vs language only and the nearest training keyframe, "
    "shift response (1 = the plan moves with the cue, 0 = ignores it), colour agreement; in the held-out "
    "episodes' successive plans, whether the moved object appears once (not left at its start, present where "
    "it went) or is duplicated. Unavailable (with the "
    "reason) where the task has no probe or no held-out transition.",
)
def cue_controllability(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(CUE_CONTROL)
    inputs = {LORA: store.data_version(LORA, None), **store.input_versions([ARROWS, EPISODES, PROBE, EDITS], task)}
    held_out, probe = load_held_out(store, task)
    reason = None
    if probe is None or held_out.true_points is None:
        reason = "no task-state probe for this task (recorded data): the gripper cannot be read from edits"
    elif not len(held_out):
        reason = "no held-out transition"
    rows: dict = {"available": reason is None, "reason": reason}
    strip = None
    if reason is None:
        import torch

        torch.set_num_threads(sweet_config.torch_threads)
        planner = load_planner(*planner_dirs(store), device=sweet_config.device)
        started = time.perf_counter()
        rows |= task_controllability(held_out, planner, probe, seed=sweet_config.planner_seed,
                                     offsets_px=OFFSETS_PX, directions=DIRECTIONS, margin_px=MARGIN_PX, examples=2)
        strip = rows.pop("strip")
        rows |= {"planner": planner.name, "cue_retrieval_radius": getattr(planner, "cue_retrieval_radius", 0.0),
                 **probe_resolution(store, task),
                 "seconds": round(time.perf_counter() - started, 1)}
        rows["plan_objects"] = held_out_plan_objects(store, task, probe)
        context.log.info(f"{task}: {rows['displaced_cues']} moved cues on {rows['transitions']} held-out transitions: "
                         f"cue following {rows['cue_following_px']:.1f} px, language only "
                         f"{rows['language_only_px']:.1f} px, shift response {rows['shift_response']:.2f}")
        for split, p in rows["plan_objects"].items():
            context.log.info(f"{task}: {split} plans: the moved object appears once in {p['counts']['once']} of "
                             f"{p['keyframes']} keyframes, duplicated in {p['counts']['duplicated']}")
    else:
        context.log.info(f"{task}: controllability unavailable: {reason}")
    with store.write(CUE_CONTROL, task, inputs=inputs, code_version=version_of(context)) as tmp:
        (tmp / CUE_CONTROL_FILE).write_text(json.dumps(rows, indent=1))
        preview = preview_metadata(strip, tmp / "preview.png") if strip is not None else {}
    numbers = {k: MetadataValue.float(round(float(rows[k]), 3)) for k in
               ("cue_following_px", "language_only_px", "nearest_px", "shift_response", "colour_agreement_flipped")
               if rows.get(k) is not None}
    once = rows.get("plan_objects", {}).get("heldout", {}).get("once_share")
    if once is not None:
        numbers["plan_object_once_share"] = MetadataValue.float(round(once, 3))
    return MaterializeResult(data_version=DataVersion(store.data_version(CUE_CONTROL, task)),
                             metadata={"available": rows["available"], **({"reason": reason} if reason else {}),
                                       **numbers, "inputs": MetadataValue.json(inputs), **preview})

