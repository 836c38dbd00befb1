"""Stage 3: arrow-rendered source keyframes and the planner's training triplets."""


from collections import Counter

from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset

from resources import ArtifactStore
from resources.artifacts import ANNOTATIONS, ANNOTATIONS_FILE, ARROWS, DATASET_DIR, EPISODES
from resources.metadata import preview_metadata, version_of
from resources.partitions import task_partitions
from sweet_pipeline.data.lerobot_io import read_episodes
from sweet_pipeline.keyframes.annotation_io import load_annotations
from sweet_pipeline.keyframes.arrows import keyframe_strip
from sweet_pipeline.keyframes.triplets import build_triplets, save_triplets

ASSET = ARROWS
CODE_VERSION = "arrows-1"


@asset(
    name=ASSET,
    partitions_def=task_partitions,
    deps=[EPISODES, ANNOTATIONS],
    code_version=CODE_VERSION,
    group_name="keyframes",
    kinds={"opencv"},
    description="Source keyframes with the semi-transparent cue drawn (OpenCV), and the planner's training "
    "triplets (arrow frame, prompt, target keyframe) plus the plain frame for arrow dropout.",
)
def arrow_frames(context: AssetExecutionContext, store: ArtifactStore):
    task = context.partition_key
    inputs = store.input_versions([EPISODES, ANNOTATIONS], task)
    episodes = read_episodes(store.path(EPISODES, task) / DATASET_DIR, task)
    _, annotations = load_annotations(store.path(ANNOTATIONS, task) / ANNOTATIONS_FILE)
    arrays, infos = build_triplets(episodes, annotations)
    context.log.info(f"{task}: {len(infos)} triplets from {len(episodes)} episodes")
    with store.write(ASSET, task, inputs=inputs, code_version=version_of(context)) as tmp:
        save_triplets(tmp, arrays, infos)
        first = [i for i, info in enumerate(infos) if info.episode_index == infos[0].episode_index]
        tiles, labels = [], []
        for i in first:
            tiles += [arrays["arrow_frames"][i], arrays["target_frames"][i]]
            labels += [f"cue {infos[i].step}", f"k{infos[i].step}"]
        preview = preview_metadata(keyframe_strip(tiles, labels), tmp / "preview.png")
    version = store.data_version(ASSET, task)
    return MaterializeResult(
        data_version=DataVersion(version),
        metadata={
            "triplets": len(infos),
            "image_size": int(arrays["arrow_frames"].shape[1]),
            "cues": MetadataValue.json(dict(Counter(i.cue for i in infos))),
            "path": MetadataValue.path(str(store.path(ASSET, task))),
            "inputs": MetadataValue.json(inputs),
            **preview,
        },
    )
