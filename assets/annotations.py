"""Stage 2: keyframe annotations: from a human annotation file where one is given, else from the phase
labels (simulated episodes) or the keyframe proposer (recorded episodes: gripper transitions and
end-effector speed, arrows from the projected gripper track)."""


from collections import Counter
from pathlib import Path

import numpy as np
from dagster import (
    AssetCheckResult,
    AssetCheckSpec,
    AssetExecutionContext,
    DataVersion,
    Failure,
    MaterializeResult,
    MetadataValue,
    asset,
)

from resources import ArtifactStore, SweetConfig
from resources.artifacts import ANNOTATIONS, ANNOTATIONS_FILE, DATASET_DIR, EPISODES
from resources.metadata import version_of
from resources.partitions import task_partitions
from sweet_pipeline.data.lerobot_io import FPS, camera_matrix_of, read_episodes, read_sweet_meta
from sweet_pipeline.errors import InputError
from sweet_pipeline.keyframes.annotate import annotate_from_phases
from sweet_pipeline.keyframes.annotation_io import AnnotationError, load_annotations, save_annotations
from sweet_pipeline.keyframes.proposer import annotate_from_proposal
from sweet_pipeline.tasks import get_task_spec

ASSET = ANNOTATIONS
CODE_VERSION = "annotations-3"  # 3: proposed keyframes for recorded episodes


@asset(
    name=ASSET,
    partitions_def=task_partitions,
    deps=[EPISODES],
    code_version=CODE_VERSION,
    group_name="keyframes",
    check_specs=[AssetCheckSpec("annotation_integrity", asset=ASSET, blocking=True,
                                description="schema-valid, monotonic indices inside each episode, one "
                                "keyframe per subtask of the task spec, non-empty texts")],
    description="One keyframe per task-critical moment with subtask text, gripper transition and arrow/circle "
    "cue (gripper image positions from robosuite's camera projection). A human file in "
    "sweet_config.annotations_dir/<task>.json (sweet-annotations/1) replaces the phase-derived keyframes.",
)
def keyframe_annotations(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(ANNOTATIONS)
    spec = get_task_spec(task)
    inputs = store.input_versions([EPISODES], task)
    dataset = store.path(EPISODES, task) / DATASET_DIR
    meta = read_sweet_meta(dataset)
    episodes = read_episodes(dataset, task, with_images=False)
    human = Path(sweet_config.annotations_dir) / f"{task}.json" if sweet_config.annotations_dir else None
    if human is not None and human.exists():
        _, annotations = load_annotations(human, {e.meta["episode_index"]: len(e) for e in episodes})
        source = str(human)
    else:
        camera = camera_matrix_of(meta)
        fps = float(meta.get("source_fps") or FPS)
        try:
            # simulated episodes carry phase labels; recorded ones get proposed keyframes (gripper + speed)
            annotations = [annotate_from_phases(spec, e, e.meta["episode_index"], camera, meta["image_size"])
                           if e.phases is not None else
                           annotate_from_proposal(spec, e, e.meta["episode_index"], camera, meta["image_size"], fps)
                           for e in episodes]
        except InputError as exc:
            raise Failure(description=f"{task}: {exc}") from exc
        source = "phases" if all(e.phases is not None for e in episodes) else "proposer"
    context.log.info(f"{task}: annotated {len(annotations)} episodes from {source}")
    with store.write(ASSET, task, inputs=inputs, code_version=version_of(context)) as tmp:
        save_annotations(tmp / ANNOTATIONS_FILE, task, annotations)
        # integrity: re-load through the validating reader, against the episodes' real lengths
        problems = []
        try:
            _, reloaded = load_annotations(tmp / ANNOTATIONS_FILE, {e.meta["episode_index"]: len(e) for e in episodes})
            problems += [f"episode {a.episode_index}: {len(a.transitions)} transitions, task has {spec.editing_horizon}"
                         for a in reloaded if len(a.transitions) != spec.editing_horizon]
        except AnnotationError as exc:
            problems.append(str(exc))
        if problems:  # blocking, and before the switch: the last good annotations stay in place
            raise Failure(description=f"{task}: annotations fail their integrity check, the last good artifact is "
                          f"kept: {'; '.join(problems[:5])}", metadata={"problems": MetadataValue.json(problems[:20])})
    cues = Counter(t.cue for a in annotations for t in a.transitions)
    colours = Counter(t.gripper_transition for a in annotations for t in a.transitions)
    gaps = [t.end_frame - t.start_frame for a in annotations for t in a.transitions]
    version = store.data_version(ASSET, task)
    return MaterializeResult(
        data_version=DataVersion(version),
        metadata={
            "episodes": len(annotations),
            "transitions": sum(len(a.transitions) for a in annotations),
            "source": source,
            "cues": MetadataValue.json(dict(cues)),
            "gripper_transitions": MetadataValue.json(dict(colours)),
            "mean_frames_per_transition": MetadataValue.float(float(np.mean(gaps))),
            "path": MetadataValue.path(str(store.path(ASSET, task) / ANNOTATIONS_FILE)),
            "inputs": MetadataValue.json(inputs),
        },
        check_results=[AssetCheckResult(check_name="annotation_integrity", passed=not problems,
                                        metadata={"problems": MetadataValue.json(problems[:20])})],
    )
