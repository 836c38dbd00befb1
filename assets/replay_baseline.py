"""Stage 8c: Table 2's simplest baseline, per task: on the closed loop's own seeds, replay open loop the actions
of the training demonstration whose object started nearest (position and yaw). No camera, no planner, no model:
a predictor that does not beat it has learned no more than to repeat the nearest trajectory."""

import json
import time

import numpy as np
from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset
from tqdm import tqdm

from assets.evaluation_plans import evaluation_seeds
from resources import ArtifactStore, SweetConfig
from resources.artifacts import EPISODES, REPLAY, TRIALS_FILE, load_episodes
from resources.metadata import renderer_retry_policy, version_of
from resources.partitions import task_partitions
from resources.pools import SIMULATION_POOL
from sweet_pipeline.evaluation.replay_baseline import REPLAY_VARIANT, NearestDemoReplay, as_trial, summarise
from sweet_pipeline.sim.env import make_env
from sweet_pipeline.tasks import get_task_spec

ASSET = REPLAY
CODE_VERSION = "replay-1"


@asset(
    retry_policy=renderer_retry_policy(), pool=SIMULATION_POOL,
    name=ASSET, partitions_def=task_partitions, deps=[EPISODES], code_version=CODE_VERSION,
    group_name="evaluation", kinds={"robosuite", "mujoco"},
    description="Nearest-demonstration replay on the closed loop's seeds: the training demo whose object started "
    "nearest (xy and yaw) is replayed open loop from each seed's initial state; success by the env's own check. "
    "Table 2's do-nothing-smart baseline.",
)
def replay_baseline(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(ASSET)
    seeds, protocol, demo_dataset = evaluation_seeds(sweet_config, store, task)
    inputs = {f"{EPISODES}[{task}]": store.data_version(EPISODES, task)}
    episodes = load_episodes(store, task, with_images=False)
    train = [e for e in episodes if e.meta.get("split") == "train"]
    # the robomimic protocol starts each trial from a held-out demo's first state, as the closed loop does
    starts = {e.meta["episode_index"]: e.sim_states[0] for e in episodes} if demo_dataset else {}
    replay = NearestDemoReplay(train, with_yaw=True, source=f"{store.path(EPISODES, task)} (raw_episodes[{task}])")
    context.log.info(f"{task}: nearest-demo replay on {len(seeds)} seeds ({protocol}) from {len(train)} training demos")
    sim = make_env(get_task_spec(task), 64)  # nothing is rendered: the camera's size changes no result
    t0 = time.perf_counter()
    try:
        results = []
        for i, seed in enumerate(tqdm(seeds, desc=f"{task} replay baseline")):
            results.append(replay.run(sim, seed, starts.get(seed)))
            if (i + 1) % 25 == 0:
                context.log.info(f"{task}: replayed {i + 1}/{len(seeds)} seeds, {sum(r.success for r in results)} "
                                 "succeeded")
    finally:
        sim.close()
    seconds = time.perf_counter() - t0
    summary = summarise(results)
    with store.write(ASSET, task, inputs=inputs, code_version=version_of(context)) as tmp:
        # in the closed loop's trial form, so the report's Table 2 merges it as one more row
        (tmp / TRIALS_FILE).write_text(json.dumps([as_trial(r) for r in results], indent=1))
        (tmp / "summary.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "results"}, indent=1))
    low, high = summary["wilson95"]
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, task)),
        metadata={"variant": REPLAY_VARIANT, "seeds": len(seeds), "protocol": protocol, "train_demos": len(train),
                  "successes": summary["successes"],
                  "success_rate": MetadataValue.float(round(summary["success_rate"], 4) if seeds else float("nan")),
                  "wilson95": f"{100 * low:.1f}-{100 * high:.1f} %",
                  "mean_start_distance_cm": MetadataValue.float(round(summary["mean_start_distance_cm"] or 0.0, 2)),
                  "seconds": MetadataValue.float(round(seconds, 1)),
                  "seconds_per_trial": MetadataValue.float(round(seconds / max(1, len(seeds)), 2)),
                  "inputs": MetadataValue.json(inputs), "path": MetadataValue.path(str(store.path(ASSET, task))),
                  "median_replayed_steps": int(np.median([r.steps for r in results])) if results else 0},
    )
