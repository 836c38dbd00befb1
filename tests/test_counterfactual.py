"""Counterfactual keyframes (issue #19): the arm really goes where the cue says, and the frame shows it."""

import numpy as np
import pytest

from sweet_pipeline.data.schema import finger_opening
from sweet_pipeline.evaluation.probe import CLOSED_WIDTH
from sweet_pipeline.keyframes.annotate import annotate_from_phases
from sweet_pipeline.keyframes.arrows import draw_cue
from sweet_pipeline.planner.data import TransitionSampler
from sweet_pipeline.sim.counterfactual import (
    COUNTERFACTUAL_SPLIT,
    CounterfactualConfig,
    counterfactual_triplets,
    displaced_world_target,
    draw_offset,
    drive_to,
    label_agreement,
    route,
)
from sweet_pipeline.sim.env import project_points


@pytest.fixture(scope="module")
def counterfactuals(lift_sim, lift_episodes):
    for e in lift_episodes:
        e.meta["split"] = "train"
    camera = lift_sim.camera_matrix()
    annotations = [annotate_from_phases(lift_sim.spec, e, i, camera, lift_sim.image_size)
                   for i, e in enumerate(lift_episodes)]
    cfg = CounterfactualConfig(per_transition=2, flip_fraction=0.5, seed=3)
    arrays, infos = counterfactual_triplets(lift_sim, lift_episodes, annotations, camera, cfg, progress=False)
    return arrays, infos, annotations


def test_a_displaced_world_target_lands_on_the_asked_pixel(lift_sim, lift_episodes):
    camera, size = lift_sim.camera_matrix(), lift_sim.image_size
    end = lift_episodes[0].eef_pos[-1]
    for offset in ([6.0, 0.0], [0.0, -8.0], [-5.0, 5.0]):
        goal = displaced_world_target(end, np.array(offset), camera, size)
        moved = project_points(goal[None], camera, size)[0] - project_points(end[None], camera, size)[0]
        assert np.allclose(moved, offset, atol=0.3), (offset, moved)


def test_counterfactual_keyframes_show_the_arm_where_their_cue_ends(lift_sim, lift_episodes, counterfactuals):
    arrays, infos, annotations = counterfactuals
    transitions = [t for a in annotations for t in a.transitions]
    assert len(infos) == 2 * len(transitions)
    assert {i.split for i in infos} == {COUNTERFACTUAL_SPLIT}
    size = lift_sim.image_size
    moved = []
    for k, info in enumerate(infos):
        true = next(t for t in annotations[info.episode_index].transitions if t.step == info.step)
        moved.append(np.linalg.norm((np.array(info.end_point) - np.array(true.end_point)) * size))
        # the cue frame is the plain source with this sample's own cue, and the plain source is the real keyframe
        episode = lift_episodes[info.episode_index]
        assert np.array_equal(arrays["source_frames"][k], episode.images[true.start_frame])
        assert np.array_equal(arrays["arrow_frames"][k], draw_cue(episode.images[true.start_frame], info.start_point,
                                                                  info.end_point, info.gripper_transition, info.cue))
        assert not np.array_equal(arrays["target_frames"][k], episode.images[true.end_frame])
    # the end points were sent 6-28 px (at 128 px; half that at 64) away, and the arm followed most of the way
    moved = np.array(moved)
    assert (moved > 1.5).all() and np.median(moved) > 3.0, moved
    # some samples were flipped to the other gripper state: the colour is part of the counterfactual
    flipped = [i.gripper_transition != next(t for t in annotations[i.episode_index].transitions
                                            if t.step == i.step).gripper_transition for i in infos]
    assert 0 < sum(flipped) < len(infos)


def test_counterfactual_frames_record_the_task_state_they_show(lift_sim, lift_episodes, counterfactuals):
    """What the task-state probe also trains on: the gripper point is the cue's end, the closed label its colour,
    and the object point is where the simulator left the cube (at its start where the arm never held it)."""
    from sweet_pipeline.keyframes.annotate import ends_closed

    arrays, infos, annotations = counterfactuals
    size = lift_sim.image_size
    assert arrays["target_points"].shape == (len(infos), 2, 2) and arrays["target_closed"].shape == (len(infos),)
    assert np.allclose(arrays["target_points"][:, 0], [i.end_point for i in infos], atol=1e-6)
    assert np.array_equal(arrays["target_closed"], [float(ends_closed(i.gripper_transition)) for i in infos])
    camera = lift_sim.camera_matrix()
    for k, info in enumerate(infos):
        episode = lift_episodes[info.episode_index]
        if info.step == 0:  # the reach-and-grasp: the cube has not left the table
            start = project_points(episode.object_pos[info.start_frame][None], camera, size)[0] / size
            assert np.linalg.norm((arrays["target_points"][k, 1] - start) * size) < 2.0, (k, info)


def test_counterfactual_frames_record_the_finger_opening_and_show_their_label(counterfactuals):
    """Half the end states flipped, every Lift frame shows the state its label says (Can: 14 of 24 did not while
    the gripper switched only on arrival); the opening is the simulator's, so a closed frame reads below the width."""
    arrays, infos, _ = counterfactuals
    opening = arrays["target_finger_opening"]
    assert opening.shape == (len(infos),) and (opening > -0.01).all() and (opening < 0.09).all()
    assert 0 < arrays["target_closed"].sum() < len(infos)  # both states drawn
    agreement = label_agreement(arrays, CLOSED_WIDTH)
    assert agreement["frames"] == len(infos) and agreement["showing_their_label"] == len(infos), agreement


def test_label_agreement_counts_each_way_and_knows_old_exemplars():
    arrays = {"target_closed": np.array([1, 1, 0, 0], np.float32),
              "target_finger_opening": np.array([0.03, 0.079, 0.079, 0.01], np.float32)}
    assert label_agreement(arrays, 0.07) == {"frames": 4, "showing_their_label": 2,
                                             "labelled_closed_showing_open": 1, "labelled_open_showing_closed": 1}
    assert label_agreement({"target_closed": arrays["target_closed"]}, 0.07) is None


def test_counterfactual_samples_keep_their_cue_and_join_the_retrieval_pool(lift_episodes, counterfactuals):
    from sweet_pipeline.keyframes.triplets import build_triplets

    arrays_cf, infos_cf, annotations = counterfactuals
    arrays, infos = build_triplets(lift_episodes, annotations)
    sampler = TransitionSampler(arrays, infos, arrow_dropout=1.0, retrieval_fraction=1.0, retrieval_strength=0.3,
                                cue_retrieval_radius=0.01, counterfactuals=(arrays_cf, infos_cf))
    assert len(sampler) == len(infos) + len(infos_cf)
    batch = sampler.sample(np.random.default_rng(0), 64)
    # with dropout 1, real samples lose their cue and counterfactual ones keep theirs
    kept = (batch.condition != batch.source).any(axis=(1, 2, 3))
    assert kept.any() and not kept.all()
    cf_frames = arrays_cf["arrow_frames"].reshape(len(infos_cf), -1)
    for condition, has_cue in zip(batch.condition, kept):
        if has_cue:
            assert (cf_frames == condition.reshape(-1)).all(1).any()
    assert batch.init is not None and batch.init_mask.all()


def test_max_samples_draws_a_seeded_subset_in_episode_order(lift_sim, lift_episodes, counterfactuals):
    _, _, annotations = counterfactuals
    cfg = CounterfactualConfig(per_transition=1, flip_fraction=1.0, max_samples=3, seed=5)
    _, infos = counterfactual_triplets(lift_sim, lift_episodes, annotations, lift_sim.camera_matrix(), cfg,
                                       progress=False)
    assert len(infos) == 3
    assert [i.episode_index for i in infos] == sorted(i.episode_index for i in infos)
    # flip 1.0: every sample ends in the other gripper state than its demonstration's
    for info in infos:
        true = next(t for t in annotations[info.episode_index].transitions if t.step == info.step)
        assert info.gripper_transition.split("->")[1] != true.gripper_transition.split("->")[1]
    with pytest.raises(ValueError, match="max_samples"):
        CounterfactualConfig(max_samples=-1)


def test_displaced_exemplars_keep_the_gripper_state_and_fill_the_bank_between_demonstrations(lift_sim, lift_episodes,
                                                                                             counterfactuals):
    """Same-state counterfactuals (planner_displaced_exemplars): the arm ends elsewhere in the demonstration's own
    gripper state, and a cue pointing where one ends retrieves it rather than the nearest demonstration."""
    from sweet_pipeline.keyframes.annotate import ends_closed
    from sweet_pipeline.keyframes.triplets import build_triplets
    from sweet_pipeline.planner.exemplars import ExemplarBank

    _, _, annotations = counterfactuals
    cfg = CounterfactualConfig(per_transition=1, flip_fraction=0.0, min_offset_px=2.0, seed=7)
    arrays_cf, infos_cf = counterfactual_triplets(lift_sim, lift_episodes, annotations, lift_sim.camera_matrix(), cfg,
                                                  progress=False)
    demo = {(a.episode_index, t.step): t for a in annotations for t in a.transitions}
    assert len(infos_cf) == len(demo)
    for info in infos_cf:
        true = demo[(info.episode_index, info.step)]
        assert ends_closed(info.gripper_transition) == ends_closed(true.gripper_transition)
    arrays, infos = build_triplets(lift_episodes, annotations)
    bank = ExemplarBank.concatenate([ExemplarBank.from_transitions(arrays, infos),
                                     ExemplarBank.from_transitions(arrays_cf, infos_cf, COUNTERFACTUAL_SPLIT)])
    # the displaced exemplar that ends farthest from every demonstration's end of its subtask
    def gap(k: int) -> float:
        return min(np.linalg.norm(np.subtract(infos_cf[k].end_point, t.end_point))
                   for t in demo.values() if t.step == infos_cf[k].step)
    k = max(range(len(infos_cf)), key=gap)
    assert gap(k) * lift_sim.image_size > 1.0
    info = infos_cf[k]
    got = bank.nearest(arrays["source_frames"][:1], [info.prompt], cue_end_points=[info.end_point], cue_radius=1e-4,
                       cue_end_closed=[ends_closed(info.gripper_transition)])
    assert np.array_equal(got[0], arrays_cf["target_frames"][k])


def test_the_end_gripper_state_is_commanded_even_where_the_arm_stalls(lift_sim, lift_episodes):
    # a target 1 m up is out of the arm's reach: it stalls on the way, and the frame must still show the
    # gripper state the sample's cue colour and label say (before, the state switched only on arrival, and
    # 14 of 24 Can frames showed the other one)
    episode = lift_episodes[0]
    lift_sim.reset(episode.seed)
    lift_sim.set_flat_state(episode.sim_states[0])
    start = np.asarray(episode.eef_pos[0], float)
    cfg = CounterfactualConfig(max_steps=60)
    target = start + [0.0, 0.0, 1.0]
    obs = drive_to(lift_sim, target, np.asarray(episode.eef_quat[0], float), -1.0, 1.0, cfg)
    assert np.linalg.norm(np.asarray(obs["robot0_eef_pos"]) - target) > 0.2  # it did not get there
    assert finger_opening(np.asarray(obs["robot0_gripper_qpos"])) < CLOSED_WIDTH


def test_a_long_carry_goes_over_the_scene_and_a_reach_goes_straight():
    cfg = CounterfactualConfig()
    start, target = np.array([0.0, -0.3, 0.9]), np.array([0.1, 0.3, 0.92])
    up, across, down = route(start, target, True, cfg)
    assert up[2] == across[2] == target[2] + cfg.lift_above_m and np.allclose(up[:2], start[:2])
    assert np.allclose(across[:2], target[:2]) and np.array_equal(down, target)
    assert len(route(start, target, False, cfg)) == 1  # not carrying: straight, as the experts reach
    assert len(route(start, start + [0.02, 0.02, 0.0], True, cfg)) == 1  # a short carry: straight


def test_displaced_ends_stay_inside_the_frame_and_an_end_off_it_draws_none():
    # a gripper at or past the frame's edge is cut off: neither the bank nor the probe can use that frame
    cfg = CounterfactualConfig(min_offset_px=20.0, max_offset_px=28.0, border_px=6.0, seed=0)
    rng = np.random.default_rng(0)
    for end in ([8.0, 8.0], [120.0, 64.0], [64.0, 125.0]):  # near a corner and two edges, at 128 px
        for _ in range(50):
            offset = draw_offset(rng, np.array(end), 128, cfg)
            assert offset is not None
            assert 20.0 - 1e-9 <= np.linalg.norm(offset) <= 28.0 + 1e-9
            assert np.all(np.array(end) + offset >= 6.0) and np.all(np.array(end) + offset <= 122.0)
    assert draw_offset(rng, np.array([-40.0, -40.0]), 128, cfg) is None  # no 20-28 px move gets it 6 px inside
    half = draw_offset(rng, np.array([4.0, 32.0]), 64, cfg)  # at 64 px offsets and border halve
    assert 10.0 - 1e-9 <= np.linalg.norm(half) <= 14.0 + 1e-9 and 4.0 + half[0] >= 3.0
    with pytest.raises(ValueError, match="border_px"):
        CounterfactualConfig(border_px=-1.0)
