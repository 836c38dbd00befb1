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
