"""Stage 6: the predictor's training set: chunks inside keyframe intervals, with real and filtered
edited goal keyframes (the Real / Gen / Mix variants share chunks and action labels)."""

import json

import numpy as np
from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset
from safetensors.numpy import load_file, save_file

from assets.annotations import ANNOTATIONS_FILE
from assets.annotations import ASSET as ANNOTATIONS
from assets.arrow_frames import ASSET as ARROWS
from assets.episodes import ASSET as EPISODES
from assets.episodes import DATASET_DIR
from assets.filtered_edits import ASSET as FILTERED
from assets.filtered_edits import FILTER_FILE, SOURCES, candidate_edits, plan_episode_order
from assets.metadata import preview_metadata
from assets.partitions import task_partitions
from assets.planner import EDITS
from resources import ArtifactStore, SweetConfig
from sweet_pipeline.data.lerobot_io import read_episodes
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.keyframes.triplets import load_triplets
from sweet_pipeline.predictor.dataset import interval_chunks

ASSET = "mixed_dataset"
CODE_VERSION = "mixed-2"  # 2: edited goals from several sources (single-step edits, plan keyframes)
INDEX_FILE = "mixed_dataset.json"
GOALS_FILE = "edited_goals.safetensors"


def load_training_set(store: ArtifactStore, task: str):
    """(training episodes, their annotations, {(episode_index, step): (n, H, W, 3) kept edited goals}, stride)
    for a task."""
    index = json.loads((store.path(ASSET, task) / INDEX_FILE).read_text())
    goals = load_file(str(store.path(ASSET, task) / GOALS_FILE))["edited_goals"]
    _, annotations = load_annotations(store.path(ANNOTATIONS, task) / ANNOTATIONS_FILE)
    by_index = {a.episode_index: a for a in annotations}
    episodes = [e for e in read_episodes(store.path(EPISODES, task) / DATASET_DIR, task)
                if e.meta["episode_index"] in set(index["episodes"])]
    rows: dict[tuple[int, int], list[int]] = {}
    for g in index["edited_goals"]:
        rows.setdefault((g["episode_index"], g["step"]), []).append(g["row"])
    edited = {key: goals[r] for key, r in rows.items()}
    return episodes, [by_index[e.meta["episode_index"]] for e in episodes], edited, index["chunk_stride"]


@asset(
    name=ASSET, partitions_def=task_partitions, deps=[FILTERED, EDITS, EPISODES, ANNOTATIONS, ARROWS],
    code_version=CODE_VERSION, group_name="predictor", kinds={"lerobot"},
    description="Training chunks (H actions from frame t inside each keyframe interval, stride from config) "
    "and their goal keyframes: Real = the recorded keyframe, Gen = the planner's edits that passed the filter "
    "(from the sources in edited_goal_sources; one drawn per sample), "
    "Mix = each batch half and half. Actions past an interval's end are copies of its last action, masked as "
    "padding.",
)
def mixed_dataset(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    inputs = store.input_versions([FILTERED, EDITS, EPISODES, ANNOTATIONS, ARROWS], task)
    sources = list(sweet_config.edited_goal_sources)
    unknown = set(sources) - set(SOURCES)
    if unknown:
        raise ValueError(f"config field edited_goal_sources: unknown {sorted(unknown)}; known: {', '.join(SOURCES)}")
    verdicts = [v for v in json.loads((store.path(FILTERED, task) / FILTER_FILE).read_text())["edits"]
                if v["source"] in sources]
    edits = load_file(str(store.path(EDITS, task) / "edits.safetensors"))
    plan_episodes = plan_episode_order(store, task)
    _, infos = load_triplets(store.path(ARROWS, task))
    _, annotations = load_annotations(store.path(ANNOTATIONS, task) / ANNOTATIONS_FILE)
    episodes = read_episodes(store.path(EPISODES, task) / DATASET_DIR, task, with_images=False)
    train_ids = {e.meta["episode_index"] for e in episodes if e.meta["split"] == "train"}
    train_annotations = [a for a in annotations if a.episode_index in train_ids]
    kept = [v for v in verdicts if v["passed"]]
    chunks = interval_chunks(train_annotations, sweet_config.chunk_stride)
    kept_keys = {(v["episode_index"], v["step"]) for v in kept}
    edited_chunks = sum((train_annotations[c.episode].episode_index, c.step) in kept_keys for c in chunks)
    counts = {"real": len(chunks), "gen": edited_chunks, "mix": len(chunks) + edited_chunks}
    per_step = {f"k{m}": len({v["episode_index"] for v in kept if v["step"] == m})
                for m in sorted({v["step"] for v in verdicts})}
    context.log.info(f"{task}: {len(chunks)} chunks in {len(train_annotations)} episodes; {len(kept)}/{len(verdicts)} "
                     f"candidate edits ({', '.join(sources)}) kept; intervals with one, per step {per_step} "
                     f"({edited_chunks} chunks)")
    with store.write(ASSET, task, inputs=inputs, code_version=CODE_VERSION) as tmp:
        shape = edits["single_step_with_arrow"].shape[1:]
        goals = np.concatenate([candidate_edits(edits, plan_episodes, infos, [v["triplet"]], v["source"])
                                for v in kept]) if kept else np.zeros((0, *shape), np.uint8)
        save_file({"edited_goals": np.ascontiguousarray(goals)}, str(tmp / GOALS_FILE))
        (tmp / INDEX_FILE).write_text(json.dumps({
            "chunk_stride": sweet_config.chunk_stride, "episodes": sorted(train_ids),
            "edited_goal_sources": sources,
            "edited_goals": [{"row": r, "episode_index": v["episode_index"], "step": v["step"],
                              "triplet": v["triplet"], "source": v["source"]}
                             for r, v in enumerate(kept)],
            "chunks_per_variant": counts}, indent=1))
        preview = preview_metadata(keyframe_strip(list(goals[:6]), [f"kept k{v['step']} {v['source'][:6]}"
                                                                  for v in kept[:6]]),
                                   tmp / "preview.png") if kept else {}
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, task)),
        metadata={"episodes": len(train_ids), "chunk_stride": sweet_config.chunk_stride,
                  "chunks_real": counts["real"], "chunks_gen": counts["gen"], "chunks_mix": counts["mix"],
                  "kept_edited_goals": len(kept), "candidate_edited_goals": len(verdicts),
                  "intervals_with_kept_edit_per_step": MetadataValue.json(per_step),
                  "edited_goal_sources": MetadataValue.json(sources),
                  "inputs": MetadataValue.json(inputs), **preview},
    )
