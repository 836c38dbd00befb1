"""Where artifacts live: shared by the Dagster store resource and the CLI (which has no Dagster)."""

from __future__ import annotations

import os
from pathlib import Path


def sweet_home() -> Path:
    return Path(os.environ.get("SWEET_HOME", ".sweet"))


def artifact_dir(asset: str, partition: str | None = None, home: str | Path | None = None) -> Path:
    """``<home>/artifacts/<asset>/<partition or _>``: the last good materialisation of an asset."""
    # multi-partition keys ("lift|mix") become nested folders
    leaf = partition.replace("|", "/") if partition else "_"
    return Path(home or sweet_home()).resolve() / "artifacts" / asset / leaf
