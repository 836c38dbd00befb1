"""Helpers for the modules that read the whole tiny graph (the `pipeline` fixture in conftest.py)."""

import shutil
from pathlib import Path

from dagster import DagsterInstance

from resources import ArtifactStore


def copy_tiny_pipeline(build: Path, dest: Path) -> tuple[ArtifactStore, DagsterInstance]:
    """A private copy of the built store and its SQLite instance."""
    shutil.copytree(build / "home", dest / "home", symlinks=True)  # the store's "current version" links
    shutil.copytree(build / "dagster", dest / "dagster")
    return ArtifactStore(root=str(dest / "home")), DagsterInstance.from_config(str(dest / "dagster"))


def stale_after(pipeline: tuple[ArtifactStore, DagsterInstance], overrides: dict) -> set[str]:
    """The assets a change of settings would mark stale in this store."""
    from assets.definitions import build_definitions
    from assets.stale import stale_partitions

    store, instance = pipeline
    defs = build_definitions("tiny", store.root, overrides=overrides)
    return {key.to_user_string() for key, _, _ in stale_partitions(defs, instance)}
