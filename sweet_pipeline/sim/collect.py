"""Collecting scripted demonstrations: run the task's expert from consecutive reset seeds, keep the
successful runs, render only those, until each split's quota is met or its attempt budget is spent."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.sim.env import SimEnv, scene_variant
from sweet_pipeline.sim.rollout import render_episode, run_expert


@dataclass(frozen=True)
class Quota:
    split: str  # "train", "heldout" or "unseen"
    first_seed: int
    episodes: int
    scene: str = "default"  # the scene variant its kept episodes are rendered in (sweet_pipeline.sim.env.SCENES)


@dataclass
class CollectionStats:
    attempts: int = 0
    kept: int = 0
    sim_seconds: float = 0.0
    render_seconds: float = 0.0
    lengths: list[int] = field(default_factory=list)
    seeds: list[int] = field(default_factory=list)
    splits: list[str] = field(default_factory=list)
    scenes: list[str] = field(default_factory=list)


def collect_expert_episodes(sim: SimEnv, quotas: list[Quota], stats: CollectionStats, noise_std: float = 0.08,
                            max_attempts_factor: float = 1.5,
                            log: Callable[[str], None] | None = None) -> Iterator[Episode]:
    """Yield rendered successful expert episodes, split by split; a split tries at most
    ``max(wanted, wanted * max_attempts_factor)`` seeds. ``stats`` is filled in as they come (the caller
    checks ``stats.kept`` against the quotas: a short split is its decision to refuse)."""
    total = sum(q.episodes for q in quotas)
    for quota in quotas:
        kept = 0
        budget = max(quota.episodes, int(quota.episodes * max_attempts_factor))
        for seed in range(quota.first_seed, quota.first_seed + budget):
            if kept == quota.episodes:
                break
            t0 = time.perf_counter()
            episode, ok = run_expert(sim, seed, noise_std=noise_std)
            stats.sim_seconds += time.perf_counter() - t0
            stats.attempts += 1
            if not ok:
                if log:
                    log(f"{sim.spec.name}: seed {seed}: expert failed, episode discarded")
                continue
            t0 = time.perf_counter()
            with sim.scene(scene_variant(quota.scene)):
                render_episode(sim, episode)  # only kept episodes are rendered
            stats.render_seconds += time.perf_counter() - t0
            kept += 1
            stats.kept += 1
            stats.lengths.append(len(episode))
            stats.seeds.append(seed)
            stats.splits.append(quota.split)
            stats.scenes.append(quota.scene)
            if log:
                log(f"{sim.spec.name}: episode {stats.kept}/{total} ({quota.split}, seed {seed}, {len(episode)} steps)")
            yield episode
