import json
import os
import subprocess
import sys
import time

import pytest

from resources.artifact_store import ArtifactMissing, ArtifactStore, content_hash


def test_write_is_atomic_and_failures_keep_the_last_good_artifact(tmp_path):
    store = ArtifactStore(root=str(tmp_path))
    with store.write("thing", "lift", inputs={"up": "abc"}, code_version="v1") as tmp:
        (tmp / "a.txt").write_text("good")
    good = store.data_version("thing", "lift")
    assert store.manifest("thing", "lift")["inputs"] == {"up": "abc"}

    with pytest.raises(RuntimeError):
        with store.write("thing", "lift") as tmp:
            (tmp / "a.txt").write_text("half")
            raise RuntimeError("interrupted")
    assert (store.path("thing", "lift") / "a.txt").read_text() == "good"
    assert store.data_version("thing", "lift") == good
    leftovers = [p.name for p in store.path("thing", "lift").parent.iterdir() if ".tmp-" in p.name]
    assert leftovers == []

    with store.write("thing", "lift") as tmp:
        (tmp / "a.txt").write_text("better")
    assert store.data_version("thing", "lift") != good


def test_a_journal_outlives_writes_until_its_setup_changes_or_it_is_dropped(tmp_path):
    store = ArtifactStore(root=str(tmp_path))
    journal = store.journal_dir("thing", "lift", "setup-a")
    journal.mkdir()
    (journal / "1.npz").write_text("done")
    with pytest.raises(RuntimeError):
        with store.write("thing", "lift"):
            raise RuntimeError("killed")
    with store.write("thing", "lift") as tmp:  # a write sweeps temporaries, not the journal
        (tmp / "a.txt").write_text("good")
    assert store.journal_dir("thing", "lift", "setup-a") == journal and (journal / "1.npz").exists()
    assert store.partitions("thing") == ["lift"]
    other = store.journal_dir("thing", "lift", "setup-b")  # the setup changed: the old journal is no use
    assert not journal.exists() and other.name.endswith("setup-b")
    other.mkdir()
    store.drop_journals("thing", "lift")
    assert not other.exists() and (store.path("thing", "lift") / "a.txt").read_text() == "good"


def test_missing_artifact_says_what_to_do(tmp_path):
    with pytest.raises(ArtifactMissing, match="materialise it first"):
        ArtifactStore(root=str(tmp_path)).manifest("raw_episodes", "can")


def test_training_run_key_changes_with_inputs_and_settings():
    """A checkpoint is resumed only by a run of the same inputs and settings: new data = new run."""
    from resources.artifacts import run_key

    a = run_key({"raw_episodes[lift]": "v1", "raw_episodes[can]": "v2"}, 0, 700)
    assert a == run_key({"raw_episodes[can]": "v2", "raw_episodes[lift]": "v1"}, 0, 700)  # order-free
    assert a != run_key({"raw_episodes[lift]": "v9", "raw_episodes[can]": "v2"}, 0, 700)
    assert a != run_key({"raw_episodes[lift]": "v1", "raw_episodes[can]": "v2"}, 0, 800)


WRITER = """
import sys
from pathlib import Path
from resources.artifact_store import ArtifactStore
store = ArtifactStore(root=sys.argv[1])
with store.write("thing", "lift", code_version=sys.argv[2]) as tmp:
    print("writing", flush=True)
    for i in range(int(sys.argv[3])):
        (tmp / f"part-{i:03d}.bin").write_bytes(sys.argv[2].encode() * 4096)
print("done", flush=True)
"""


def _intact(store: ArtifactStore, allowed: set[str]) -> str:
    """The artifact resolves to one complete version: manifest present, content hash matching, every
    file of the same generation. Returns that generation."""
    manifest = store.manifest("thing", "lift")
    path = store.path("thing", "lift")
    assert content_hash(path) == manifest["data_version"], "files of a version do not match its manifest"
    generation = manifest["code_version"]
    assert generation in allowed
    parts = sorted(path.glob("part-*.bin"))
    assert parts and {p.read_bytes() for p in parts} == {generation.encode() * 4096}
    return generation


def _writer(root, generation: str, files: int, crash_at: str | None = None) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    env.pop("SWEET_STORE_CRASH_AT", None)
    if crash_at:
        env["SWEET_STORE_CRASH_AT"] = crash_at
    return subprocess.Popen([sys.executable, "-c", WRITER, str(root), generation, str(files)], env=env,
                            stdout=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_a_writer_killed_at_any_instant_leaves_the_last_good_artifact(tmp_path):
    """SIGKILL a materialisation at the named points of the switch and at 20 random instants of the
    write: each time the last good (or the new, complete) artifact is readable, and a rerun succeeds."""
    store = ArtifactStore(root=str(tmp_path))
    assert _writer(tmp_path, "g0", 50).wait(timeout=60) == 0
    good = {"g0"}
    for k, point in enumerate(["before-version-rename", "before-switch", "after-switch"]):
        proc = _writer(tmp_path, f"c{k}", 50, crash_at=point)
        assert proc.wait(timeout=60) == -9
        survivor = _intact(store, good | {f"c{k}"})
        assert survivor == (f"c{k}" if point == "after-switch" else max(good)), point
        good = {survivor}
    # how long one whole write takes here, so that the kill instants span writing, hashing, fsync and switch
    proc = _writer(tmp_path, "timed", 300)
    assert proc.stdout.readline().strip() == "writing"
    t0 = time.perf_counter()
    assert proc.stdout.readline().strip() == "done" and proc.wait(timeout=60) == 0
    duration = time.perf_counter() - t0
    good = {_intact(store, {"timed"})}
    outcomes = []
    for k in range(20):
        proc = _writer(tmp_path, f"r{k:02d}", 300)
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(duration * 1.1 * k / 19)  # spread evenly over the write, its hashing, fsync and switch
        proc.kill()
        proc.wait(timeout=60)
        survivor = _intact(store, good | {f"r{k:02d}"})
        outcomes.append(survivor != next(iter(good)))
        good = {survivor}
    print(f"random kills: {sum(outcomes)} of {len(outcomes)} after the switch")
    assert _writer(tmp_path, "final", 5).wait(timeout=60) == 0  # a rerun after all that succeeds
    assert _intact(store, {"final"}) == "final"
    parent = store.path("thing", "lift").parent
    versions = [p for p in parent.iterdir() if ".v-" in p.name]
    assert len(versions) <= 2, "old versions are swept"


def test_a_store_from_before_versioning_is_migrated_at_the_next_write(tmp_path):
    legacy = tmp_path / "artifacts" / "thing" / "lift"
    legacy.mkdir(parents=True)
    (legacy / "a.txt").write_text("old")
    (legacy / "_sweet_manifest.json").write_text(json.dumps({"data_version": "x", "inputs": {}}))
    store = ArtifactStore(root=str(tmp_path))
    assert (store.path("thing", "lift") / "a.txt").read_text() == "old"
    with store.write("thing", "lift") as tmp:
        (tmp / "a.txt").write_text("new")
    assert legacy.is_symlink() and (store.path("thing", "lift") / "a.txt").read_text() == "new"
