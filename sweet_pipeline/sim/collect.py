"""Collecting scripted demonstrations: run the task's expert from consecutive reset seeds, keep the
successful runs, render only those, until each split's quota is met or its attempt budget is spent.

A collection can keep an :class:`EpisodeJournal`: every attempt is written to it as it finishes, and a
collection restarted after a kill replays the journal's attempts instead of simulating them again (a
cpu-table2 Can build is ~16 min of simulation and rendering; without it a killed build began at episode 1).
"""

from __future__ import annotations

import json
import os
import time
import uuid
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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
    resumed: int = 0  # attempts replayed from a journal instead of simulated


# the arrays of a simulated episode the journal keeps (everything run_expert and render_episode fill in)
JOURNAL_ARRAYS = ("images", "actions", "eef_pos", "eef_quat", "gripper_qpos", "object_pos", "object_quat",
                  "sim_states", "phases")


class EpisodeJournal:
    """One collection's finished attempts on disk: a kept episode as ``<split>-<seed>.npz`` of its
    arrays (read back without pickle), a failed seed as an empty ``<split>-<seed>.failed`` (each split
    renders in its own scene). Each file appears by one atomic rename, so a kill leaves every entry whole
    or absent. One journal per collection setup: the caller names the directory by it and removes it once
    the episodes are committed."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def _publish(self, name: str, write: Callable[[Path], None]) -> None:
        tmp = self.directory / f".tmp-{uuid.uuid4().hex[:8]}-{name}"
        write(tmp)
        os.replace(tmp, self.directory / name)

    def keep(self, split: str, episode: Episode) -> None:
        arrays = {k: getattr(episode, k) for k in JOURNAL_ARRAYS}
        header = json.dumps({"task": episode.task, "seed": episode.seed, "source": episode.source})

        def write(path: Path) -> None:
            with open(path, "wb") as f:
                np.savez_compressed(f, header=np.array(header), **arrays)
                f.flush()
                os.fsync(f.fileno())
        self._publish(f"{split}-{episode.seed}.npz", write)

    def fail(self, split: str, seed: int) -> None:
        self._publish(f"{split}-{seed}.failed", lambda path: path.touch())

    def lookup(self, split: str, seed: int, task: str) -> tuple[Episode | None, bool] | None:
        """``(episode, True)`` for a kept seed, ``(None, False)`` for a failed one, ``None`` if not attempted
        (or its entry is unreadable: it is attempted again)."""
        if (self.directory / f"{split}-{seed}.failed").exists():
            return None, False
        path = self.directory / f"{split}-{seed}.npz"
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                arrays = {k: data[k] for k in JOURNAL_ARRAYS}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):
            return None
        if header["task"] != task or header["seed"] != seed:
            raise ValueError(f"{path}: journal entry of {header['task']} seed {header['seed']}, expected {task} "
                             f"seed {seed}: the journal directory is shared by two collections")
        return Episode(task=task, seed=seed, source=header["source"], **arrays), True

    def __len__(self) -> int:
        return sum(1 for p in self.directory.iterdir() if p.suffix in (".npz", ".failed") and
                   not p.name.startswith("."))


def collect_expert_episodes(sim: SimEnv, quotas: list[Quota], stats: CollectionStats, noise_std: float = 0.08,
                            max_attempts_factor: float = 1.5, log: Callable[[str], None] | None = None,
                            journal: EpisodeJournal | None = None) -> Iterator[Episode]:
    """Yield rendered successful expert episodes, split by split; a split tries at most
    ``max(wanted, wanted * max_attempts_factor)`` seeds. ``stats`` is filled in as they come (the caller
    checks ``stats.kept`` against the quotas: a short split is its decision to refuse). With a
    ``journal``, attempts it holds are replayed from it and new ones are written to it."""
    total = sum(q.episodes for q in quotas)
    for quota in quotas:
        kept = 0
        budget = max(quota.episodes, int(quota.episodes * max_attempts_factor))
        for seed in range(quota.first_seed, quota.first_seed + budget):
            if kept == quota.episodes:
                break
            replayed = journal.lookup(quota.split, seed, sim.spec.name) if journal is not None else None
            if replayed is not None:
                episode, ok = replayed
                stats.resumed += 1
            else:
                t0 = time.perf_counter()
                episode, ok = run_expert(sim, seed, noise_std=noise_std)
                stats.sim_seconds += time.perf_counter() - t0
            stats.attempts += 1
            if not ok:
                if replayed is None and journal is not None:
                    journal.fail(quota.split, seed)
                if log:
                    log(f"{sim.spec.name}: seed {seed}: expert failed, episode discarded")
                continue
            if replayed is None:
                t0 = time.perf_counter()
                with sim.scene(scene_variant(quota.scene)):
                    render_episode(sim, episode)  # only kept episodes are rendered
                stats.render_seconds += time.perf_counter() - t0
                if journal is not None:
                    journal.keep(quota.split, episode)
            kept += 1
            stats.kept += 1
            stats.lengths.append(len(episode))
            stats.seeds.append(seed)
            stats.splits.append(quota.split)
            stats.scenes.append(quota.scene)
            if log:
                how = ", from the journal" if replayed is not None else ""
                log(f"{sim.spec.name}: episode {stats.kept}/{total} ({quota.split}, seed {seed}, "
                    f"{len(episode)} steps{how})")
            yield episode
