"""The task-state probe reads the commanded gripper state from where the gripper is (issue #19)."""

import json

import numpy as np
import pytest
import torch

from sweet_pipeline.data.schema import finger_opening
from sweet_pipeline.evaluation.probe import (
    CLOSED_WIDTH,
    ProbeConfig,
    TaskStateProbe,
    displaced_check_mask,
    load_probe,
    probe_labels,
    read_task_state,
    save_probe,
    train_probe,
)
from sweet_pipeline.sim.env import project_points
from sweet_pipeline.sim.finger_swaps import finger_swap_pairs


def test_open_closed_labels_follow_the_command(lift_sim, lift_episodes):
    episode = lift_episodes[0]
    camera = lift_sim.camera_matrix()
    command = probe_labels(episode, camera, 64)["closed"]
    fingers = probe_labels(episode, camera, 64, closed_from="fingers")["closed"]
    assert np.array_equal(command, (episode.gripper_command > 0).astype(np.float32))
    # the fingers lag the command by the frames they take to close: the two labels differ there only
    assert 0 < (command != fingers).sum() < 0.25 * len(command)
    with pytest.raises(ValueError, match="closed_from"):
        probe_labels(episode, camera, 64, closed_from="width")


def test_a_probe_saved_before_the_readout_existed_loads_as_it_was(tmp_path):
    torch.manual_seed(0)
    old = TaskStateProbe(ProbeConfig(image_size=32, channels=8, closed_readout="mean"))
    save_probe(old, tmp_path)
    config = json.loads((tmp_path / "probe_config.json").read_text())
    config.pop("closed_readout")
    (tmp_path / "probe_config.json").write_text(json.dumps(config))
    loaded = load_probe(tmp_path)
    assert loaded.cfg.closed_readout == "mean"
    images = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3), np.uint8)
    a, b = read_task_state(old.eval(), images), read_task_state(loaded, images)
    assert np.allclose(a["points"], b["points"]) and np.array_equal(a["closed"], b["closed"])
    with pytest.raises(ValueError, match="closed_readout"):
        ProbeConfig(closed_readout="crop")


def test_displaced_frames_take_their_share_of_each_batch_and_whole_episodes_check_the_probe():
    """Frames given as ``displaced`` are learned although the real frames outnumber them 50 to 1: real frames are
    dark with the gripper at the top left, displaced ones bright with it at the bottom right."""
    rng = np.random.default_rng(0)
    real = rng.integers(0, 40, (400, 32, 32, 3), np.uint8)
    bright = rng.integers(200, 255, (8, 32, 32, 3), np.uint8)
    real_points, bright_points = np.full((400, 2, 2), 0.2, np.float32), np.full((8, 2, 2), 0.8, np.float32)
    cfg = ProbeConfig(image_size=32, input_size=None, channels=8, steps=80, batch_size=16, lr=5e-3)
    with_displaced, _ = train_probe(real, real_points, np.zeros(400, np.float32), cfg, progress=False,
                                    displaced=(bright, bright_points, np.ones(8, np.float32)))
    without, _ = train_probe(real, real_points, np.zeros(400, np.float32), cfg, progress=False)
    read_with, read_without = read_task_state(with_displaced, bright), read_task_state(without, bright)
    assert np.abs(read_with["points"] - 0.8).mean() < 0.15 < np.abs(read_without["points"] - 0.8).mean()
    assert read_with["closed"].mean() > 0.9 and read_without["closed"].mean() < 0.1
    # every 4th episode by rank is held back whole; fewer than 4 episodes hold none back
    mask = displaced_check_mask([12, 3, 3, 7, 9, 20, 12, 15, 31, 40])
    assert mask.tolist() == [True, False, False, False, False, False, True, False, False, True]
    assert displaced_check_mask([1, 2, 5, 8]).tolist() == [False, False, False, True]
    assert not displaced_check_mask([1, 2, 1, 5]).any()
    with pytest.raises(ValueError, match="displaced_fraction"):
        ProbeConfig(displaced_fraction=1.0)



def test_counterfactuals_written_before_they_recorded_the_task_state_are_refused_by_name(tmp_path):
    """A store's counterfactual exemplars from before target_points / target_closed: the probe's loader names the
    file, what is missing and what to re-materialise, rather than training on frames without labels."""
    from resources import ArtifactStore
    from resources.artifacts import COUNTERFACTUALS, displaced_frames
    from sweet_pipeline.keyframes.annotate import gripper_transition
    from sweet_pipeline.keyframes.triplets import COUNTERFACTUAL_SPLIT, TripletInfo, save_triplets

    store = ArtifactStore(root=str(tmp_path))
    frames = np.zeros((1, 8, 8, 3), np.uint8)
    info = TripletInfo(0, 0, 0, 0, -1, "pick the can", gripper_transition(False, True), "arrow", (0.1, 0.1),
                       (0.2, 0.2), COUNTERFACTUAL_SPLIT)
    with store.write(COUNTERFACTUALS, "can") as tmp:
        save_triplets(tmp, {"arrow_frames": frames, "source_frames": frames, "target_frames": frames}, [info])
    with pytest.raises(ValueError, match=r"counterfactual_exemplars/\S*can\S*/triplets\.safetensors: no target_points, "
                                         r"target_closed .*re-materialise counterfactual_exemplars for can"):
        displaced_frames(store, "can")


def test_finger_swapped_frames_differ_from_the_real_one_only_at_the_fingers(lift_sim, lift_episodes):
    episode = lift_episodes[0]
    camera = lift_sim.camera_matrix()
    pairs = finger_swap_pairs(lift_sim, [episode], 6, camera, CLOSED_WIDTH, seed=0, progress=False)
    frames, points, closed = pairs["frames"], pairs["points"], pairs["closed"]
    assert len(frames) == len(points) == len(closed) == 12
    real_rows = [next(f for f in range(len(episode)) if np.array_equal(episode.images[f], frames[k]))
                 for k in range(0, 12, 2)]
    shows_closed = finger_opening(episode.gripper_qpos) < CLOSED_WIDTH
    assert closed[0::2].tolist() == shows_closed[real_rows].astype(float).tolist()
    assert np.array_equal(closed[1::2], 1.0 - closed[0::2])  # the swapped member shows the other state
    size = lift_sim.image_size
    for k, f in zip(range(0, 12, 2), real_rows):
        assert np.array_equal(points[k], points[k + 1])
        grip = project_points(episode.eef_pos[f][None], camera, size)[0]
        changed = np.argwhere(np.abs(frames[k].astype(int) - frames[k + 1].astype(int)).max(-1) > 20)
        assert 0 < len(changed) < 0.05 * size * size  # the fingers moved, and little else did
        assert np.abs(changed[:, ::-1] - grip).max() < 0.25 * size  # all of it near the gripper
    # every frame but the half-open reset ones, which the command calls open and the width closed
    reset = (np.cumsum(np.asarray(episode.gripper_command) > 0) == 0) & shows_closed
    assert reset.any()
    everything = finger_swap_pairs(lift_sim, [episode], len(episode), camera, CLOSED_WIDTH, seed=0, progress=False)
    assert len(everything["frames"]) == 2 * (len(episode) - reset.sum())


def test_finger_pairs_take_their_share_of_each_batch_as_whole_pairs():
    """Real frames are all open; a pair is a frame and the same frame with a bright patch, labelled closed.
    Only a probe given the pairs learns that the patch means closed."""
    rng = np.random.default_rng(0)
    real = rng.integers(0, 60, (200, 32, 32, 3), np.uint8)
    base = rng.integers(0, 60, (40, 32, 32, 3), np.uint8)
    patched = base.copy()
    patched[:, 12:20, 12:20] = 255
    pair_frames = np.stack([base, patched], 1).reshape(80, 32, 32, 3)
    pair_closed = np.tile([0.0, 1.0], 40).astype(np.float32)
    points = np.full((200, 2, 2), 0.5, np.float32)
    cfg = ProbeConfig(image_size=32, input_size=None, channels=8, steps=120, batch_size=16, lr=5e-3,
                      displaced_fraction=0.0)
    with_pairs, _ = train_probe(real, points, np.zeros(200, np.float32), cfg, progress=False,
                                finger_pairs=(pair_frames, np.full((80, 2, 2), 0.5, np.float32), pair_closed))
    without, _ = train_probe(real, points, np.zeros(200, np.float32), cfg, progress=False)
    test = rng.integers(0, 60, (20, 32, 32, 3), np.uint8)
    test[:, 12:20, 12:20] = 255
    assert read_task_state(with_pairs, test)["closed"].mean() > 0.9
    assert read_task_state(without, test)["closed"].mean() < 0.1
    assert read_task_state(with_pairs, real[:20])["closed"].mean() < 0.1
    with pytest.raises(ValueError, match="whole pairs"):
        train_probe(real, points, np.zeros(200, np.float32), cfg, progress=False,
                    finger_pairs=(pair_frames[:79], np.full((79, 2, 2), 0.5, np.float32), pair_closed[:79]))
    with pytest.raises(ValueError, match="finger_pair_fraction"):
        ProbeConfig(displaced_fraction=0.5, finger_pair_fraction=0.5)


def test_a_nan_closed_label_teaches_positions_only():
    """Patched frames labelled closed are outnumbered 2 to 1 by patched frames labelled open (as the frames after a
    command switch, where the fingers do not show the command yet): labelled, those teach that the patch means
    open; as NaN they leave the open/closed loss, and the patch reads closed."""
    rng = np.random.default_rng(0)
    plain = rng.integers(0, 60, (100, 32, 32, 3), np.uint8)
    patched = rng.integers(0, 60, (150, 32, 32, 3), np.uint8)
    patched[:, 12:20, 12:20] = 255
    frames, points = np.concatenate([plain, patched]), np.full((250, 2, 2), 0.5, np.float32)
    labelled = np.concatenate([np.zeros(100), np.ones(50), np.zeros(100)]).astype(np.float32)
    masked = labelled.copy()
    masked[150:] = np.nan
    cfg = ProbeConfig(image_size=32, input_size=None, channels=8, steps=120, batch_size=16, lr=5e-3,
                      displaced_fraction=0.0)
    test = rng.integers(0, 60, (20, 32, 32, 3), np.uint8)
    test[:, 12:20, 12:20] = 255
    with_nan, losses = train_probe(frames, points, masked, cfg, progress=False)
    assert np.isfinite(losses).all()
    assert read_task_state(with_nan, test)["closed"].mean() > 0.9
    assert read_task_state(with_nan, plain[:20])["closed"].mean() < 0.1
    contradicted, _ = train_probe(frames, points, labelled, cfg, progress=False)
    assert read_task_state(contradicted, test)["closed"].mean() < 0.5
    # a batch with no label at all still trains the positions
    _, losses = train_probe(frames, points, np.full(250, np.nan, np.float32), ProbeConfig(
        image_size=32, input_size=None, channels=8, steps=5, batch_size=8, displaced_fraction=0.0), progress=False)
    assert np.isfinite(losses).all()


def test_fingers_show_the_command_except_while_they_move(lift_episodes):
    """Settled frames: where probe_labels' command and finger rules agree. A demonstration has both kinds: the
    frames after its close command, while the fingers are still open, do not show the command."""
    from sweet_pipeline.evaluation.probe import fingers_show_command

    episode = lift_episodes[0]
    settled = fingers_show_command(episode)
    commanded = np.asarray(episode.gripper_command) > 0
    fingers = finger_opening(episode.gripper_qpos) < CLOSED_WIDTH
    assert settled.shape == (len(episode),) and np.array_equal(settled, commanded == fingers)
    assert settled.any() and not settled.all()
    assert not settled[np.argmax(commanded)]  # the first closed-command frame: fingers still open


def _gripper_frames(rng: np.random.Generator, n: int, mark: str) -> tuple[np.ndarray, np.ndarray]:
    """32 px frames of dark noise with a grey 4 x 4 "gripper" at a random point and, for ``mark="fingers"``, a
    2 x 2 white mark just under it (closed); ``"far"`` puts the mark 14 px away; ``"none"`` leaves it out."""
    frames = rng.integers(0, 40, (n, 32, 32, 3), np.uint8)
    points = np.zeros((n, 2, 2), np.float32)
    for i in range(n):
        x, y = rng.integers(4, 14, 2) if mark == "far" else rng.integers(4, 25, 2)
        frames[i, y - 2:y + 2, x - 2:x + 2] = 150
        if mark != "none":
            mx, my = (x + 14, y + 14) if mark == "far" else (x, y + 3)
            frames[i, my:my + 2, mx - 1:mx + 1] = 255
        points[i, 0] = (x / 32, y / 32)
        points[i, 1] = (0.5, 0.5)
    return frames, points


def test_the_finger_reader_reads_the_fingers_at_the_gripper_and_learns_from_settled_frames_only(tmp_path):
    """Closed = a small white mark under the gripper. Training frames with the mark but labelled open (as the
    frames after a command switch while the fingers still move), outnumbering the closed ones, are marked
    unsettled and must not teach the reader; a mark away from the gripper is not the fingers. The reader
    survives saving, and a probe saved without one loads without one."""
    rng = np.random.default_rng(0)
    closed_frames, closed_points = _gripper_frames(rng, 120, "fingers")
    open_frames, open_points = _gripper_frames(rng, 120, "none")
    moving_frames, moving_points = _gripper_frames(rng, 200, "fingers")
    frames = np.concatenate([closed_frames, open_frames, moving_frames])
    points = np.concatenate([closed_points, open_points, moving_points])
    command = np.concatenate([np.ones(120), np.zeros(320)]).astype(np.float32)
    settled = np.arange(440) < 240
    cfg = ProbeConfig(image_size=32, input_size=None, channels=8, steps=300, batch_size=16, lr=5e-3,
                      displaced_fraction=0.0, finger_crop_px=12, finger_steps=300, finger_batch_size=16)
    probe, _ = train_probe(frames, points, command, cfg, progress=False, settled=settled)
    test_closed, test_closed_points = _gripper_frames(rng, 40, "fingers")
    test_far, _ = _gripper_frames(rng, 40, "far")
    read = read_task_state(probe, test_closed)
    assert np.abs(read["points"][:, 0] - test_closed_points[:, 0]).max() * 32 < 3  # the crop is where the gripper is
    assert read["closed"].mean() > 0.9
    assert read_task_state(probe, test_far)["closed"].mean() < 0.1
    assert read_task_state(probe, _gripper_frames(rng, 40, "none")[0])["closed"].mean() < 0.1
    # every frame labelled, the moving ones too: the mark is more often labelled open than closed
    unmasked, _ = train_probe(frames, points, command, cfg, progress=False)
    assert read_task_state(unmasked, test_closed)["closed"].mean() < 0.5
    # saved and loaded, it reads the same; an older probe's config (no finger_crop_px) loads without a reader
    save_probe(probe, tmp_path)
    loaded = load_probe(tmp_path)
    assert loaded.fingers is not None
    assert np.array_equal(read_task_state(loaded, test_closed)["closed"], read["closed"])
    config = json.loads((tmp_path / "probe_config.json").read_text())
    config.pop("finger_crop_px")
    (tmp_path / "probe_config.json").write_text(json.dumps(config))
    (tmp_path / "probe.safetensors").unlink()
    save_probe(TaskStateProbe(ProbeConfig(image_size=32, channels=8)), tmp_path)  # weights without a reader
    (tmp_path / "probe_config.json").write_text(json.dumps(config))
    assert load_probe(tmp_path).fingers is None
    with pytest.raises(ValueError, match="finger_crop_px"):
        ProbeConfig(finger_crop_px=30)


def test_the_finger_reader_also_learns_the_reset_frames(lift_episodes):
    """The reader's real frames: the settled ones and the frames before the first close command, whose
    half-open reset fingers the 0.07 m width calls closed while the command is open; not the frames after a
    command switch while the fingers move."""
    from sweet_pipeline.evaluation.probe import finger_reader_frames, fingers_show_command

    episode = lift_episodes[0]
    frames, settled = finger_reader_frames(episode), fingers_show_command(episode)
    commanded = np.asarray(episode.gripper_command) > 0
    reset = np.arange(len(episode)) < np.argmax(commanded)
    assert np.array_equal(frames, settled | reset)
    assert frames[0] and not settled[0]  # the reset fingers are half-open: closed by width, open by command
    assert not frames[np.argmax(commanded)]  # the first closed-command frame: fingers still open


def test_the_reader_trained_beside_the_keypoints_is_bit_for_bit_the_reader_trained_after_them():
    """``train_probe`` trains the finger reader in a second thread: every weight must equal training the keypoints
    and then the reader in one thread, and the global generator must end where that order left it."""
    rng = np.random.default_rng(0)
    closed_frames, closed_points = _gripper_frames(rng, 60, "fingers")
    open_frames, open_points = _gripper_frames(rng, 60, "none")
    frames, points = np.concatenate([closed_frames, open_frames]), np.concatenate([closed_points, open_points])
    command = np.concatenate([np.ones(60), np.zeros(60)]).astype(np.float32)
    cfg = ProbeConfig(image_size=32, input_size=None, channels=8, steps=40, batch_size=16, lr=5e-3,
                      displaced_fraction=0.0, finger_crop_px=12, finger_steps=60, finger_batch_size=16)
    beside, _ = train_probe(frames, points, command, cfg, progress=False)
    after_beside = torch.rand(4)
    after, _ = train_probe(frames, points, command, cfg, progress=False, reader_in_thread=False)
    after_after = torch.rand(4)
    weights = after.state_dict()
    assert any(name.startswith("fingers.") for name in weights)
    for name, weight in beside.state_dict().items():
        assert torch.equal(weight, weights[name]), name
    assert torch.equal(after_beside, after_after)
    # and the reader did learn: it is not its initial weights
    torch.manual_seed(cfg.seed)
    initial = TaskStateProbe(cfg).fingers.state_dict()
    assert not all(torch.equal(w, beside.fingers.state_dict()[n]) for n, w in initial.items())


def test_a_failed_keypoint_phase_stops_the_reader_beside_it(monkeypatch):
    """If the keypoint loop raises, the reader's thread stops at its next step (it would otherwise hold the
    failed step's process for the reader's whole training) and the error reaches the caller."""
    import threading

    import sweet_pipeline.evaluation.probe as probe

    rng = np.random.default_rng(0)
    frames, points = _gripper_frames(rng, 40, "fingers")
    command = np.ones(40, np.float32)
    cfg = ProbeConfig(image_size=32, input_size=None, channels=8, steps=40, batch_size=16, lr=5e-3,
                      displaced_fraction=0.0, finger_crop_px=12, finger_steps=1_000_000, finger_batch_size=16)
    calls = []
    real_loss = probe.F.smooth_l1_loss

    def fails_at_step_3(*args, **kwargs):  # the keypoint loss only: the reader's is a cross-entropy
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("keypoint phase died")
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(probe.F, "smooth_l1_loss", fails_at_step_3)
    with pytest.raises(RuntimeError, match="keypoint phase died"):
        train_probe(frames, points, command, cfg, progress=False)
    readers = [t for t in threading.enumerate() if t.name.startswith("finger-reader")]
    for thread in readers:
        thread.join(timeout=30)
    assert not any(t.is_alive() for t in readers)  # a million steps would take hours
