"""Stage 0: recordings dropped into ``drop_folder``, each imported into an episode dataset (one dynamic
partition per file or directory), and the sensor that notices them.

The sensor lists the folder every ``drop_interval_seconds``; its cursor holds each entry's fingerprint
(names, sizes, modification times), so a new entry adds a partition and a changed one re-imports, each
with one run key (``name@fingerprint``). A task whose source is ``recordings``
(``episode_sources.<task> = {kind = "recordings"}``) reads every imported recording of that task; with
automation on, the episodes follow a new import and the rest of the graph follows them.
"""

import json
import time
from pathlib import Path

from dagster import (
    DataVersion,
    DefaultSensorStatus,
    Failure,
    MaterializeResult,
    MetadataValue,
    RunRequest,
    SensorEvaluationContext,
    SensorResult,
    asset,
    sensor,
)

from resources import ArtifactStore, SweetConfig
from resources.artifacts import DATASET_DIR, RECORDINGS
from resources.metadata import version_of
from resources.partitions import recording_partitions
from sweet_pipeline.data.drop_folder import read_recording, scan
from sweet_pipeline.data.lerobot_io import write_episodes
from sweet_pipeline.errors import InputError
from sweet_pipeline.tasks import get_task_spec

ASSET = RECORDINGS
CODE_VERSION = "recordings-1"


@asset(
    name=ASSET,
    partitions_def=recording_partitions,
    code_version=CODE_VERSION,
    group_name="data",
    kinds={"lerobot", "mcap"},
    description="One recording from drop_folder (robomimic HDF5, LeRobot directory, MCAP logs), read with the "
    "same readers as `sweet import` and written as an episode dataset; its task from the file (robomimic) or "
    "drop_import.task.",
)
def imported_recordings(context, sweet_config: SweetConfig, store: ArtifactStore):
    name = context.partition_key
    sweet_config = sweet_config.reads(ASSET)
    if not sweet_config.drop_folder:
        raise Failure("drop_folder is not set: there is no folder to import recordings from")
    path = Path(sweet_config.drop_folder) / name
    started = time.perf_counter()
    try:
        recording = read_recording(path, sweet_config.image_size, dict(sweet_config.drop_import))
    except (InputError, ValueError) as exc:  # the run log shows the named error
        raise Failure(description=f"{name}: {exc}") from exc
    spec = get_task_spec(recording.task)
    with store.write(ASSET, name, code_version=version_of(context)) as tmp:
        write_episodes(iter(recording.episodes), tmp / DATASET_DIR, repo_id=f"sweet/drop/{name}",
                       task_text=spec.task_text, progress=False,
                       extra_meta={"task": recording.task, "image_size": sweet_config.image_size,
                                   "camera_matrix": None, **recording.meta, "recording": name,
                                   "recording_kind": recording.kind})
    context.log.info(f"{name}: {len(recording.episodes)} {recording.kind} episodes of task {recording.task} "
                     f"in {time.perf_counter() - started:.1f} s")
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, name)),
        metadata={"kind": recording.kind, "task": recording.task, "episodes": len(recording.episodes),
                  "frames": sum(len(e) for e in recording.episodes), "source": MetadataValue.path(str(path)),
                  "fingerprint": recording.meta.get("source_files", {}).get("fingerprint", ""),
                  "path": MetadataValue.path(str(store.path(ASSET, name) / DATASET_DIR))},
    )


def recordings_sensor(config: SweetConfig, running: bool):
    """The drop-folder sensor for ``config`` (its folder and interval); started only when ``running``."""

    status = DefaultSensorStatus.RUNNING if running and config.drop_folder else DefaultSensorStatus.STOPPED

    @sensor(name="sweet_recordings", asset_selection=[ASSET], minimum_interval_seconds=config.drop_interval_seconds,
            default_status=status, description="New or changed recordings in drop_folder become imported_recordings "
            "partitions (one run key per fingerprint). Stopped unless SWEET_AUTOMATION=on and drop_folder is set.")
    def sweet_recordings(context: SensorEvaluationContext):
        if not config.drop_folder:
            return SensorResult(skip_reason="drop_folder is not set")
        seen = json.loads(context.cursor) if context.cursor else {}
        now = scan(Path(config.drop_folder))
        changed = {name: fp for name, fp in now.items() if seen.get(name) != fp}
        if not changed:
            return SensorResult(skip_reason=f"no new recordings in {config.drop_folder} ({len(now)} known)")
        known = set(context.instance.get_dynamic_partitions(recording_partitions.name))
        new = sorted(set(changed) - known)
        context.log.info(f"{len(changed)} new or changed recordings ({len(new)} new partitions) in "
                         f"{config.drop_folder}")
        return SensorResult(
            run_requests=[RunRequest(run_key=f"{name}@{fp}", partition_key=name)
                          for name, fp in sorted(changed.items())],
            dynamic_partitions_requests=[recording_partitions.build_add_request(new)] if new else [],
            cursor=json.dumps({**seen, **changed}, sort_keys=True),
        )

    return sweet_recordings
