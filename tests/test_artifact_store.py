import pytest

from resources.artifact_store import ArtifactMissing, ArtifactStore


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
    leftovers = [p.name for p in store.path("thing", "lift").parent.iterdir() if p.name.startswith(".")]
    assert leftovers == []

    with store.write("thing", "lift") as tmp:
        (tmp / "a.txt").write_text("better")
    assert store.data_version("thing", "lift") != good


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
