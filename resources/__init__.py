"""Dagster resources: configuration profiles, the artifact store, chosen by deployment."""

from __future__ import annotations

from resources.artifact_store import ArtifactStore
from resources.config import HELD_OUT_SEED_BASE, UNSEEN_SEED_BASE, SweetConfig, load_profile


def resources_for_deployment(profile: str | None = None, home: str | None = None,
                             overrides: dict | None = None) -> dict:
    """Resources for a deployment: ``profile`` (default $SWEET_PROFILE or cpu) with ``overrides``, store at
    ``home`` (default $SWEET_HOME or .sweet)."""
    store = ArtifactStore(root=home) if home else ArtifactStore()
    return {"sweet_config": load_profile(profile, overrides), "store": store}


__all__ = ["ArtifactStore", "HELD_OUT_SEED_BASE", "UNSEEN_SEED_BASE", "SweetConfig", "load_profile",
           "resources_for_deployment"]
