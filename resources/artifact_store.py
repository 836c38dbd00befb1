"""Local artifact store: one directory per (asset, partition), written atomically.

A materialisation writes into a temporary sibling directory; only when it completes is the old
artifact swapped out (rename, rename, delete), so an interrupted or failed run never leaves a
half-written artifact where the last good one was. A manifest beside the content records the
artifact's data version (content hash) and the data versions of the inputs it was built from.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dagster import ConfigurableResource
from pydantic import Field

from sweet_pipeline.paths import artifact_dir

MANIFEST = "_sweet_manifest.json"


def default_home() -> str:
    return os.environ.get("SWEET_HOME", ".sweet")


def content_hash(directory: Path) -> str:
    """sha256 over relative paths and bytes of every file (manifest excluded), in sorted order."""
    digest = hashlib.sha256()
    directory = Path(directory)
    for path in sorted(p for p in directory.rglob("*") if p.is_file() and p.name != MANIFEST):
        digest.update(str(path.relative_to(directory)).encode())
        with path.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()[:16]


class ArtifactMissing(FileNotFoundError):
    pass


class ArtifactStore(ConfigurableResource):
    root: str = Field(default_factory=default_home, description="store directory (default $SWEET_HOME or .sweet)")

    def path(self, asset: str, partition: str | None = None) -> Path:
        return artifact_dir(asset, partition, self.root)

    def manifest(self, asset: str, partition: str | None = None) -> dict:
        path = self.path(asset, partition) / MANIFEST
        if not path.exists():
            raise ArtifactMissing(f"no artifact for {asset}[{partition}] at {path.parent}: materialise it first")
        return json.loads(path.read_text())

    def data_version(self, asset: str, partition: str | None = None) -> str:
        return self.manifest(asset, partition)["data_version"]

    def input_versions(self, inputs: list[str], partition: str | None) -> dict[str, str]:
        return {name: self.data_version(name, partition) for name in inputs}

    @contextmanager
    def write(self, asset: str, partition: str | None = None, inputs: dict[str, str] | None = None,
              code_version: str | None = None) -> Iterator[Path]:
        """Yield a fresh temporary directory; on normal exit it replaces the artifact atomically.

        The manifest (with the content hash as data version) is written as the last step, so a
        directory without one is never taken for a finished artifact.
        """
        final = self.path(asset, partition)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            yield tmp
            manifest = {
                "asset": asset,
                "partition": partition,
                "data_version": content_hash(tmp),
                "code_version": code_version,
                "inputs": inputs or {},
                "created_unix": time.time(),
            }
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
            old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
            if final.exists():
                final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
