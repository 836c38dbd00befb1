"""Stage 8a: what every closed-loop trial of a seed shares, per task: the seed's ground truth (the scripted
expert run from that initial state, or a held-out demo) and its one-shot plans from the first frame, one per
cue source. The closed loop is partitioned by variant and seed block; reading the plans from here keeps its
comparison paired: every variant, in whichever step or worker it runs, tracks the very same keyframes."""

import json
import time
from pathlib import Path

import numpy as np
from dagster import AssetExecutionContext, DataVersion, Failure, MaterializeResult, MetadataValue, asset

from resources import ArtifactStore, SweetConfig
from resources.artifacts import (
    BASE,
    DATASET_DIR,
    EPISODES,
    LORA,
    PLANS,
    REUSE_FILE,
    load_episodes,
    planner_dirs,
    same_reuse,
    write_reuse,
)
from resources.metadata import preview_metadata, renderer_retry_policy, version_of
from resources.partitions import task_partitions
from resources.pools import SIMULATION_POOL
from sweet_pipeline.evaluation.closed_loop import SeedPlan, load_seed_plans, prepare_plans, save_seed_plans
from sweet_pipeline.keyframes.arrows import keyframe_strip

ASSET = PLANS
CODE_VERSION = "evaluation-plans-1"
PREVIEW_SEEDS = 3


def evaluation_seeds(sweet_config: SweetConfig, store: ArtifactStore, task: str) -> tuple[list[int], str, Path | None]:
    """(seeds, protocol, demo dataset) of the task's closed loop: reset seeds eval_seed_base + i, or, for a
    robomimic source, the authors' protocol: the first states of its held-out demos (by episode index)."""
    if sweet_config.source_for(task).kind == "robomimic":
        # each trial starts from a held-out demo's first state (never trained on)
        demo_dataset = store.path(EPISODES, task) / DATASET_DIR
        held = [e.meta["episode_index"] for e in load_episodes(store, task, with_images=False)
                if e.meta["split"] == "heldout"]
        seeds = held[: sweet_config.eval_trials]
        if not seeds and sweet_config.eval_trials:
            raise Failure(f"{task}: the robomimic source has no held-out demos to start trials from (heldout)")
        return seeds, f"robomimic demos: reset, first state of {len(seeds)} held-out demos, 10 zero-action steps", \
            demo_dataset
    seeds = [sweet_config.eval_seed_base + i for i in range(sweet_config.eval_trials)]
    return seeds, f"held-out seeds {seeds[0]}-{seeds[-1]}" if seeds else "no trials", None


def cue_sources(sweet_config: SweetConfig) -> list[str]:
    """The cue sources a seed gets a one-shot plan for: the seed's expert path (the tables' protocol), and the
    scene's poses when the scene-cue row is on."""
    return ["expert"] + (["scene"] if sweet_config.eval_scene_cues else [])


def plans_reuse_key(store: ArtifactStore, task: str) -> dict:
    """What the task's current plans were made from (its reuse.json): seeds whose plans came from the same
    inputs are the same plans, so the closed loop keys its own reuse on this, not on the plans' data version
    (which changes whenever a seed is added)."""
    path = store.path(ASSET, task) / REUSE_FILE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise Failure(f"{task}: {path} is unreadable ({err}); materialise {ASSET}[{task}] first") from err


def _preview(prepared: dict[int, SeedPlan | dict]) -> np.ndarray | None:
    rows = []
    for seed, p in list(prepared.items()):
        if isinstance(p, dict) or "expert" not in p.plans:
            continue
        truth = list(p.reference.keyframes)
        rows.append(keyframe_strip(truth, [f"{seed} k{m}" for m in range(len(truth))], height=96))
        rows.append(keyframe_strip([truth[0], *p.plans["expert"]], ["o0"] + [f"plan k{m + 1}"
                                                                      for m in range(len(p.plans["expert"]))],
                                   height=96))
        if len(rows) >= 2 * PREVIEW_SEEDS:
            break
    return np.concatenate(rows, 0) if rows else None


@asset(
    retry_policy=renderer_retry_policy(), pool=SIMULATION_POOL,
    name=ASSET, partitions_def=task_partitions, deps=[LORA, BASE, EPISODES], code_version=CODE_VERSION,
    group_name="evaluation", kinds={"robosuite", "mujoco"},
    description="Per evaluation seed: the ground truth (scripted expert from that initial state, or a held-out "
    "demo: real keyframes, cues, keyframe eef positions) and the one-shot plan from the first frame for each cue "
    "source (the expert's path; the scene's poses). Every closed-loop partition tracks these same targets.",
)
def evaluation_plans(context: AssetExecutionContext, sweet_config: SweetConfig, store: ArtifactStore):
    task = context.partition_key
    sweet_config = sweet_config.reads(ASSET)
    seeds, protocol, demo_dataset = evaluation_seeds(sweet_config, store, task)
    sources = cue_sources(sweet_config)
    inputs = {BASE: store.data_version(BASE, None), LORA: store.data_version(LORA, None),
              f"{EPISODES}[{task}]": store.data_version(EPISODES, task)}
    reuse = {"code_version": CODE_VERSION, "inputs": inputs, "protocol": "robomimic" if demo_dataset else "seeds",
             "settings": {k: getattr(sweet_config, k) for k in ("device", "image_size", "expert_noise")}}
    root = store.path(ASSET, task)
    previous = load_seed_plans(root) if same_reuse(root, reuse) else {}
    kept: dict[int, SeedPlan | dict] = {}
    for seed in seeds:  # a seed is reused when it was excluded, or has every cue source's plan
        p = previous.get(seed)
        if isinstance(p, dict):
            kept[seed] = p
        elif p is not None and set(sources) <= set(p.plans):
            kept[seed] = SeedPlan(p.reference, {c: p.plans[c] for c in sources},
                                  {c: p.plan_seconds[c] for c in sources if c in p.plan_seconds})
    to_run = [s for s in seeds if s not in kept]
    context.log.info(f"{task}: references and {'+'.join(sources)}-cue plans for {len(seeds)} seeds; {len(kept)} "
                     f"reused from the last materialisation, {len(to_run)} to make, "
                     f"{sweet_config.eval_workers} workers")
    t0 = time.perf_counter()
    new = prepare_plans(task, sweet_config.image_size, to_run, sources,
                        tuple(str(d) for d in planner_dirs(store)), workers=sweet_config.eval_workers,
                        expert_noise=sweet_config.expert_noise, device=sweet_config.device,
                        demo_dataset=demo_dataset, log=context.log.info) if to_run else {}
    seconds = time.perf_counter() - t0
    prepared = {s: {**kept, **new}[s] for s in seeds}
    made = [p for p in prepared.values() if not isinstance(p, dict)]
    with store.write(ASSET, task, inputs=inputs, code_version=version_of(context)) as tmp:
        save_seed_plans(tmp, prepared)
        write_reuse(tmp, reuse)
        preview = _preview(prepared)
        extra = preview_metadata(preview, tmp / "preview.png") if preview is not None else {}
    per_plan = [p.plan_seconds.get("expert", 0.0) for p in made]
    return MaterializeResult(
        data_version=DataVersion(store.data_version(ASSET, task)),
        metadata={"seeds": len(seeds), "protocol": protocol, "cue_sources": ", ".join(sources),
                  "excluded_seeds": len(seeds) - len(made), "reused_seeds": len(kept),
                  "expert_failures": sum(not p.reference.expert_success for p in made),
                  "seconds": MetadataValue.float(round(seconds, 1)),
                  "seconds_per_plan": MetadataValue.float(round(float(np.mean(per_plan)), 3) if per_plan else 0.0),
                  "inputs": MetadataValue.json(inputs), "path": MetadataValue.path(str(store.path(ASSET, task))),
                  **extra},
    )
