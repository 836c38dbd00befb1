"""Stage 6: the predictor's training set: chunks inside keyframe intervals, with real and filtered
edited goal keyframes (the Real / Gen / Mix variants share chunks and action labels)."""

import json

import numpy as np
from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset
from safetensors.numpy import save_file

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    ANNOTATIONS,
    ARROWS,
    EDITS,
    EPISODES,
    FILTER_FILE,
    FILTERED,
    MIXED,
    MIXED_GOALS_FILE,
    MIXED_INDEX_FILE,
    MIXED_WRIST_FILE,
    load_edits,
    load_episodes,
    load_json,
    load_task_annotations,
    load_task_triplets,
    plan_episode_order,
)
from resources.metadata import preview_metadata, version_of
from resources.partitions import task_partitions
from sweet_pipeline.evaluation.edit_filter import EDITED_GOAL_SOURCES, candidate_edits
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.predictor.dataset import interval_chunks

CODE_VERSION = "mixed-2"


@asset(
    name=MIXED, partitions_def=task_partitions, deps=[FILTERED, EDITS, EPISODES, ANNOTATIONS, ARROWS],
    code_version=CODE_VERSION, group_name="predictor", kinds={"lerobot"},
    description="Training chunks (H actions from frame t inside each keyframe interval, stride from config) "
    "and their goal keyframes: Real = the recorded keyframe, Gen = the planner's edits that passed the filter "
    "(from the sources in edited_goal_sources; one drawn per sample), "
    "Mix = each batch half and half. Actions past an interval's end are copies of its last action, masked as "
    "padding. When the task's predictor observes the wrist camera, its eye-in-hand frames, rendered from the "
    "episodes' simulator states.",
)
def mixed_dataset(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(MIXED)
    inputs = store.input_versions([FILTERED, EDITS, EPISODES, ANNOTATIONS, ARROWS], task)
    sources = list(sweet_config.edited_goal_sources)
    unknown = set(sources) - set(EDITED_GOAL_SOURCES)
    if unknown:
        raise ValueError(f"config field edited_goal_sources: unknown {sorted(unknown)}; known: "
                         f"{', '.join(EDITED_GOAL_SOURCES)}")
    verdicts = [v for v in load_json(store, FILTERED, task, FILTER_FILE)["edits"] if v["source"] in sources]
    edits, edits_index = load_edits(store, task)
    plan_episodes = plan_episode_order(edits_index)
    _, infos = load_task_triplets(store, task)
    annotations = load_task_annotations(store, task)
    episodes = load_episodes(store, task, with_images=False)
    train_ids = {e.meta["episode_index"] for e in episodes if e.meta["split"] == "train"}
    train_annotations = [a for a in annotations if a.episode_index in train_ids]
    kept = [v for v in verdicts if v["passed"]]
    chunks = interval_chunks(train_annotations, sweet_config.chunk_stride,
                             sweet_config.predictor_for(task).final_interval_tail)
    kept_keys = {(v["episode_index"], v["step"]) for v in kept}
    edited_chunks = sum((train_annotations[c.episode].episode_index, c.step) in kept_keys for c in chunks)
    counts = {"real": len(chunks), "gen": edited_chunks, "mix": len(chunks) + edited_chunks}
    per_step = {f"k{m}": len({v["episode_index"] for v in kept if v["step"] == m})
                for m in sorted({v["step"] for v in verdicts})}
    context.log.info(f"{task}: {len(chunks)} chunks in {len(train_annotations)} episodes; {len(kept)}/{len(verdicts)} "
                     f"candidate edits ({', '.join(sources)}) kept; intervals with one, per step {per_step} "
                     f"({edited_chunks} chunks)")
    with store.write(MIXED, task, inputs=inputs, code_version=version_of(context)) as tmp:
        shape = edits["single_step_with_arrow"].shape[1:]
        goals = np.concatenate([candidate_edits(edits, plan_episodes, infos, [v["triplet"]], v["source"])
                                for v in kept]) if kept else np.zeros((0, *shape), np.uint8)
        save_file({"edited_goals": np.ascontiguousarray(goals)}, str(tmp / MIXED_GOALS_FILE))
        (tmp / MIXED_INDEX_FILE).write_text(json.dumps({
            "chunk_stride": sweet_config.chunk_stride, "episodes": sorted(train_ids),
            "edited_goal_sources": sources,
            "edited_goals": [{"row": r, "episode_index": v["episode_index"], "step": v["step"],
                              "triplet": v["triplet"], "source": v["source"]}
                             for r, v in enumerate(kept)],
            "chunks_per_variant": counts}, indent=1))
        preview = preview_metadata(keyframe_strip(list(goals[:6]), [f"kept k{v['step']} {v['source'][:6]}"
                                                                  for v in kept[:6]]),
                                   tmp / "preview.png") if kept else {}
        predictor = sweet_config.predictor_for(task)
        wrist_meta = {}
        if predictor.wrist_camera:
            from sweet_pipeline.sim.rollout import render_wrist_views

            rendered = render_wrist_views(task, [e for e in episodes if e.meta["episode_index"] in train_ids],
                                          predictor.image_size, log=context.log.info, progress=False)
            wrist = {str(e.meta["episode_index"]): e.wrist_images for e in rendered}
            save_file(wrist, str(tmp / MIXED_WRIST_FILE))
            strip = [wrist[k][len(wrist[k]) * i // 5] for k in list(wrist)[:1] for i in range(5)]
            preview |= preview_metadata(keyframe_strip(strip, [f"wrist t{i}/5" for i in range(5)]),
                                        tmp / "wrist.png", key="wrist_preview")
            wrist_meta = {"wrist_frames": sum(len(v) for v in wrist.values()), "wrist_side": predictor.image_size}
    return MaterializeResult(
        data_version=DataVersion(store.data_version(MIXED, task)),
        metadata={"episodes": len(train_ids), "chunk_stride": sweet_config.chunk_stride,
                  "chunks_real": counts["real"], "chunks_gen": counts["gen"], "chunks_mix": counts["mix"],
                  "kept_edited_goals": len(kept), "candidate_edited_goals": len(verdicts),
                  "intervals_with_kept_edit_per_step": MetadataValue.json(per_step),
                  "edited_goal_sources": MetadataValue.json(sources),
                  "inputs": MetadataValue.json(inputs), **wrist_meta, **preview},
    )
