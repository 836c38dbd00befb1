import numpy as np
import pytest

from sweet_pipeline.keyframes.annotate import keyframes_from_phases
from sweet_pipeline.keyframes.phases import derive_phases
from sweet_pipeline.sim.env import make_env, project_points
from sweet_pipeline.sim.rollout import run_expert, warm_up
from sweet_pipeline.tasks import get_task_spec


def test_same_seed_same_initial_state(lift_sim):
    warm_up(lift_sim, 1234)
    a = lift_sim.flat_state()
    warm_up(lift_sim, 99)
    warm_up(lift_sim, 1234)
    assert np.array_equal(a[1:], lift_sim.flat_state()[1:])  # [0] is sim time


def test_images_are_upright_and_projection_hits_the_cube():
    # its own env, not the session's shared lift_sim: in the full suite of 2026-12-21 (this file's worker
    # shared with other modules) the shared one showed no cube at its projection; the cause was not found
    lift_sim = make_env(get_task_spec("lift"), 64)
    obs = warm_up(lift_sim, 1000)
    img = lift_sim.render()
    x, y = project_points(obs["cube_pos"], lift_sim.camera_matrix(), lift_sim.image_size)[0]
    r, g, b = img[int(round(y)), int(round(x))].astype(int)
    assert r > g + 40 and r > b + 40, "the cube (red) is where the camera projection puts it"
    # upright: the robot base is at the top of the agentview frame, the table fills the bottom rows
    assert img[-4:].mean() > img[:4].mean()
    lift_sim.close()


def test_lift_expert_records_every_field(lift_episodes):
    ep = lift_episodes[0]
    ep.validate("fixture", 0)
    spec = get_task_spec("lift")
    assert set(np.unique(ep.phases)) == set(range(len(spec.phases)))
    assert ep.images.shape[1:] == (64, 64, 3)
    assert ep.gripper_command[0] < 0 and ep.gripper_command[-1] > 0
    assert ep.object_pos[-1, 2] - ep.object_pos[0, 2] > 0.1, "lifted well past robosuite's 4 cm success"


@pytest.mark.parametrize("task", ["can", "square"])
def test_pick_place_experts_succeed(task):
    sim = make_env(get_task_spec(task), 64)
    try:
        for seed in (1000, 1001):
            episode, ok = run_expert(sim, seed)
            assert ok, f"{task} expert failed on seed {seed}"
            assert np.ptp(episode.gripper_command) == 2.0
            # every subgoal of the demonstration fits the closed loop's budget for it, with slack
            lengths = np.diff(keyframes_from_phases(sim.spec, episode.phases, "expert", seed))
            assert (lengths <= 0.9 * np.asarray(sim.spec.step_budgets(scripted=True))).all(), (seed, lengths)
            # the release keyframe shows the gripper open, as its command and cue colour say; the
            # phases derived from recorded signals alone (imported demos) end the release there too
            width = episode.gripper_qpos[:, 0] - episode.gripper_qpos[:, 1]
            release = keyframes_from_phases(sim.spec, episode.phases, "expert", seed)[-1]
            assert width[release] >= 0.075 > width[release - 1], (seed, width[release - 3:release + 1])
            derived = keyframes_from_phases(sim.spec, derive_phases(sim.spec, episode, "expert", seed), "derived", seed)
            assert abs(derived[-1] - release) <= 2 and width[derived[-1]] >= 0.07, (seed, derived, release)
    finally:
        sim.close()


def test_the_careful_grasp_slows_the_last_centimetres_and_waits_before_closing():
    """The pick-and-place experts' careful-grasp option (off by default): slow at the bottom and still for
    the dwell before the close, so a close a few steps early lands around the can, not above it."""
    sim = make_env(get_task_spec("can"), 64)
    try:
        drops = {}
        for name, options in (("default", {}), ("careful", dict(slow_descent_height=0.04, grasp_dwell_steps=4))):
            episode, ok = run_expert(sim, 1001, **options)
            assert ok, name
            close = int(np.argmax(episode.gripper_command > 0))
            z = episode.eef_pos[:, 2]
            drops[name] = (z[close - 8] - z[close], np.ptp(z[close - 4:close + 1]))
        assert drops["default"][0] > 0.04, drops  # full speed: 6.4 cm in the last 8 steps at this seed
        assert drops["careful"][0] < 0.025 and drops["careful"][1] < 0.005, drops
    finally:
        sim.close()


def test_clean_labels_execute_the_noise_and_record_the_experts_own_action():
    """run_expert(clean_labels=True), DART-style: the noise moves the arm (the states leave the noise-free
    run's) but the recorded actions are the expert's noise-free ones (the first equals the noise-free run's,
    where the default records the noise)."""
    sim = make_env(get_task_spec("lift"), 64)
    try:
        clean, ok_clean = run_expert(sim, 1002, noise_std=0.0)
        dart, ok_dart = run_expert(sim, 1002, noise_std=0.2, clean_labels=True)
        noisy, _ = run_expert(sim, 1002, noise_std=0.2)
    finally:
        sim.close()
    assert ok_clean and ok_dart
    assert np.allclose(dart.actions[0], clean.actions[0]) and not np.allclose(noisy.actions[0], clean.actions[0])
    assert not np.allclose(dart.eef_pos[5], clean.eef_pos[5], atol=1e-4)


@pytest.mark.parametrize("task", ["lift", "can", "square"])
def test_scene_cues_point_where_the_expert_goes(task):
    """The user-specified cue mode in simulation: cues computed from the object and target poses end
    near the gripper's image position at the keyframes of an expert run from the same state."""
    from sweet_pipeline.evaluation.closed_loop import cue_steps, expert_reference

    sim = make_env(get_task_spec(task), 64)
    try:
        reference = expert_reference(sim, 1000, noise_std=0.0)
        obs = warm_up(sim, 1000)
        steps = cue_steps(sim, obs, reference, "scene")
        truth = [t.end_point for t in reference.annotation.transitions]
        assert len(steps) == sim.spec.editing_horizon
        for step, true_end, kf in zip(steps, truth, sim.spec.keyframes):
            assert step.arrow.gripper_transition == kf.gripper_transition
            assert np.linalg.norm(np.subtract(step.arrow.end_point, true_end)) < 0.05, (task, step.prompt)
        assert steps[-1].arrow.cue == ("circle" if task != "lift" else "arrow")
        assert [s.arrow for s in cue_steps(sim, obs, reference, "none")] == [None] * len(steps)
    finally:
        sim.close()


def test_env_construction_is_reproducible_whatever_the_global_rng():
    """robosuite draws Lift's cube size at construction from numpy's global RNG; two envs built from
    different RNG states (two processes, two closed-loop workers) must still hold the same cube, and
    the caller's RNG stream must be left as it was."""
    sizes = []
    for state in (1, 2):
        np.random.seed(state)
        sim = make_env(get_task_spec("lift"), 32)
        try:
            sizes.append(np.array(sim.env.cube.size))
            after = np.random.random()
            np.random.seed(state)
            assert after == np.random.random(), "make_env consumed the caller's global RNG"
        finally:
            sim.close()
    np.testing.assert_array_equal(sizes[0], sizes[1])


def test_a_killed_collection_resumes_from_its_journal(lift_sim, tmp_path, monkeypatch):
    """The journal keeps each finished attempt (kept episodes and failed seeds); a collection restarted
    after a kill replays them without simulating and yields what an uninterrupted one would."""
    import sweet_pipeline.sim.collect as collect

    simulated = []
    real_run_expert = collect.run_expert

    def counting_run_expert(sim, seed, **kwargs):
        simulated.append(seed)
        episode, ok = real_run_expert(sim, seed, **kwargs)
        return episode, ok and seed != 2001  # one failed seed, as the expert sometimes fails

    monkeypatch.setattr(collect, "run_expert", counting_run_expert)
    quotas = [collect.Quota("train", 2000, 2), collect.Quota("heldout", 3000, 1)]
    journal = collect.EpisodeJournal(tmp_path / "journal")
    first = collect.collect_expert_episodes(lift_sim, quotas, collect.CollectionStats(), journal=journal)
    kept_before_kill = next(first)
    first.close()  # killed after the first kept episode
    assert simulated == [2000] and len(journal) == 1

    simulated.clear()
    stats = collect.CollectionStats()
    resumed = list(collect.collect_expert_episodes(lift_sim, quotas, stats, journal=collect.EpisodeJournal(
        tmp_path / "journal")))
    assert simulated == [2001, 2002, 3000] and stats.resumed == 1
    assert stats.seeds == [2000, 2002, 3000] and stats.attempts == 4 and stats.splits == ["train", "train", "heldout"]
    for name in collect.JOURNAL_ARRAYS:
        assert np.array_equal(getattr(resumed[0], name), getattr(kept_before_kill, name)), name
    resumed[0].validate("journal", 0)

    simulated.clear()
    again = list(collect.collect_expert_episodes(lift_sim, quotas, collect.CollectionStats(), journal=journal))
    assert simulated == [] and [e.seed for e in again] == [2000, 2002, 3000]  # the failed seed is not re-run
    assert np.array_equal(again[2].images, resumed[2].images)
