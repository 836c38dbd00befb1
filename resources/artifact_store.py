"""Local artifact store: one directory per (asset, partition), switched atomically.

``artifacts/<asset>/<partition>`` is a symbolic link to a complete version directory beside it
(``.<partition>.v-<id>``). A materialisation writes a new version directory, fsyncs its files and
the directory, runs the caller's blocking checks, and only then replaces the link with one
``rename`` of a new link over it: at every instant the path names either the last good version or
the new one, never nothing and never a half-written one (a SIGKILL at any point leaves the last
good artifact readable; tests/test_artifact_store.py kills writers at 20+ instants). The version
before the current one is kept, so a reader that resolved the path just before a switch still
reads one complete version; older versions and stale temporaries are swept at the next write.
Readers resolve the link once (``ArtifactStore.path``) and read every file from that version.

A manifest beside the content records the artifact's data version (content hash) and the data
versions of the inputs it was built from; it is written last, so a directory without one is never
taken for a finished artifact. A store written before versioning (plain directories) is migrated
in place at the first write of each artifact.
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


VERSION_TAG = ".v-"  # .<leaf>.v-<id>: a version directory
TMP_TAG = ".tmp-"  # .<leaf>.tmp-<id>: a version being written, or a link being swapped in
JOURNAL_TAG = ".journal-"  # .<leaf>.journal-<key>: resumable work towards a version, kept across failures
KEEP_VERSIONS = 2  # the current one and the one before (a reader may have resolved it just before a switch)


def _fsync_tree(directory: Path) -> None:
    """fsync every file, then every directory bottom-up, so the version is on disk before the switch."""
    for path in sorted(directory.rglob("*"), key=lambda p: len(p.parts), reverse=True):
        if path.is_file() and not path.is_symlink():
            with path.open("rb") as fh:
                os.fsync(fh.fileno())
    for path in sorted([directory, *(p for p in directory.rglob("*") if p.is_dir())],
                       key=lambda p: len(p.parts), reverse=True):
        _fsync_dir(path)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _crash_point(name: str) -> None:
    """Test hook: ``SWEET_STORE_CRASH_AT=<name>`` kills the process here (the crash-consistency test)."""
    if os.environ.get("SWEET_STORE_CRASH_AT") == name:
        os.kill(os.getpid(), 9)


def switch_link(final: Path, target_name: str) -> None:
    """Point the link ``final`` at ``target_name`` (a sibling) with one atomic rename."""
    link_tmp = final.parent / f".{final.name}{TMP_TAG}link-{uuid.uuid4().hex[:8]}"
    os.symlink(target_name, link_tmp)
    _crash_point("before-switch")
    os.replace(link_tmp, final)
    _crash_point("after-switch")
    _fsync_dir(final.parent)


def sweep(final: Path) -> None:
    """Remove this artifact's stale temporaries and every version but the newest ``KEEP_VERSIONS``
    (the current one always stays)."""
    parent, leaf = final.parent, final.name
    if not parent.exists():
        return
    current = os.readlink(final) if final.is_symlink() else None
    versions = []
    for entry in parent.iterdir():
        if entry.name.startswith(f".{leaf}{TMP_TAG}"):
            if entry.is_symlink() or entry.is_file():
                entry.unlink(missing_ok=True)
            else:
                shutil.rmtree(entry, ignore_errors=True)
        elif entry.name.startswith(f".{leaf}{VERSION_TAG}") or entry.name.startswith(f".{leaf}.old-"):
            versions.append(entry)
    versions.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    kept = {current} | {v.name for v in versions[:KEEP_VERSIONS]}
    for v in versions:
        if v.name not in kept:
            shutil.rmtree(v, ignore_errors=True)


class ArtifactStore(ConfigurableResource):
    root: str = Field(default_factory=default_home, description="store directory (default $SWEET_HOME or .sweet)")

    def path(self, asset: str, partition: str | None = None) -> Path:
        """The artifact's current version directory (the link resolved once: read every file from it)."""
        final = artifact_dir(asset, partition, self.root)
        return final.parent / os.readlink(final) if final.is_symlink() else final

    def manifest(self, asset: str, partition: str | None = None) -> dict:
        path = self.path(asset, partition) / MANIFEST
        if not path.exists():
            raise ArtifactMissing(f"no artifact for {asset}[{partition}] at {path.parent}: materialise it first")
        return json.loads(path.read_text())

    def data_version(self, asset: str, partition: str | None = None) -> str:
        return self.manifest(asset, partition)["data_version"]

    def partitions(self, asset: str) -> list[str]:
        """The partitions of a (single-dimension) partitioned asset that have a materialised artifact."""
        folder = artifact_dir(asset, "x", self.root).parent
        if not folder.is_dir():
            return []
        return sorted(p.name for p in folder.iterdir() if not p.name.startswith(".") and (self.path(asset, p.name)
                                                                                           / MANIFEST).exists())

    def input_versions(self, inputs: list[str], partition: str | None) -> dict[str, str]:
        return {name: self.data_version(name, partition) for name in inputs}

    def journal_dir(self, asset: str, partition: str | None, key: str) -> Path:
        """A directory for resumable work towards this artifact (``raw_episodes``' finished demonstrations),
        named by ``key``, a hash of what the work is for. Unlike a version being written it outlives a
        failed or killed materialisation; journals of any other key (a changed setup) are removed here,
        and ``drop_journals`` removes this one once its work is committed."""
        final = artifact_dir(asset, partition, self.root)
        final.parent.mkdir(parents=True, exist_ok=True)
        journal = final.parent / f".{final.name}{JOURNAL_TAG}{key}"
        self.drop_journals(asset, partition, keep=journal)
        return journal

    def drop_journals(self, asset: str, partition: str | None, keep: Path | None = None) -> None:
        """Remove this artifact's journals (but ``keep``)."""
        final = artifact_dir(asset, partition, self.root)
        for entry in final.parent.glob(f".{final.name}{JOURNAL_TAG}*") if final.parent.is_dir() else []:
            if entry != keep:
                shutil.rmtree(entry, ignore_errors=True)

    @contextmanager
    def write(self, asset: str, partition: str | None = None, inputs: dict[str, str] | None = None,
              code_version: str | None = None) -> Iterator[Path]:
        """Yield a fresh version directory; on normal exit (the caller's checks raised nothing inside the
        block) it becomes the artifact with one atomic link switch. On an exception nothing changes."""
        final = artifact_dir(asset, partition, self.root)
        if final.parent.is_symlink():
            # the asset was partitioned more coarsely in an older store (closed_loop_eval[lift] before its seed
            # blocks, now [lift|mix@b0]): drop that link so new partitions are not written into its last
            # version; the version directory itself stays, hidden, beside it
            final.parent.unlink()
        final.parent.mkdir(parents=True, exist_ok=True)
        sweep(final)
        version = final.parent / f".{final.name}{TMP_TAG}{uuid.uuid4().hex[:8]}"
        version.mkdir()
        try:
            yield version
            manifest = {
                "asset": asset,
                "partition": partition,
                "data_version": content_hash(version),
                "code_version": code_version,
                "inputs": inputs or {},
                "created_unix": time.time(),
            }
            (version / MANIFEST).write_text(json.dumps(manifest, indent=2))
            _fsync_tree(version)
            _crash_point("before-version-rename")
            committed = final.parent / f".{final.name}{VERSION_TAG}{manifest['data_version']}-{uuid.uuid4().hex[:8]}"
            version.rename(committed)
            if final.exists() and not final.is_symlink():
                # a store from before versioning: the plain directory becomes a version first (one-time)
                legacy = final.parent / f".{final.name}{VERSION_TAG}legacy-{uuid.uuid4().hex[:8]}"
                final.rename(legacy)
            switch_link(final, committed.name)
        except BaseException:
            shutil.rmtree(version, ignore_errors=True)
            raise
        sweep(final)
