"""Goal-conditioned predictor: chunk rule, goal variants, training resume, lerobot save/load,
samplers, closed-loop trial, Wilson intervals, the edit filter."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from sweet_pipeline.evaluation.stats import success_table, wilson_interval
from sweet_pipeline.keyframes.annotate import annotate_from_phases
from sweet_pipeline.predictor.configuration_goal_diffusion import ACTION, CURRENT_IMAGE, GOAL_IMAGE, PredictorSettings
from sweet_pipeline.predictor.dataset import GoalChunkDataset
from sweet_pipeline.predictor.modeling_goal_diffusion import (
    GoalPolicy,
    PredictorTrainConfig,
    build_policy,
    load_raw_weights,
    save_predictor,
    train_predictor,
)

TINY = PredictorSettings(image_size=32, down_dims=(16, 32), diffusion_step_embed_dim=16, num_inference_steps=2,
                         spatial_softmax_num_keypoints=8)


@pytest.fixture(scope="module")
def annotations(lift_sim, lift_episodes):
    return [annotate_from_phases(lift_sim.spec, e, i, lift_sim.camera_matrix(), lift_sim.image_size)
            for i, e in enumerate(lift_episodes)]


@pytest.fixture(scope="module")
def dataset(lift_episodes, annotations):
    # an "edited" goal for the first transition of episode 0 only: a recognisable constant image
    edited = {(annotations[0].episode_index, 1): np.full((64, 64, 3), 77, np.uint8)}
    return GoalChunkDataset(lift_episodes, annotations, TINY, stride=4, edited_goals=edited)


def test_chunks_stop_at_the_interval_end_and_see_its_keyframe(dataset, lift_episodes):
    for cid, c in enumerate(dataset.chunks):
        item = dataset.item(cid, edited=False)
        n_real = min(TINY.horizon, c.interval_end - c.start)
        ep = lift_episodes[c.episode]
        assert np.allclose(item[ACTION][:n_real], ep.actions[c.start:c.start + n_real])
        assert not item["action_is_pad"][:n_real].any() and item["action_is_pad"][n_real:].all()
        # padding repeats the interval's last action, never the next subgoal's
        assert np.allclose(item[ACTION][n_real:], ep.actions[c.interval_end - 1])
        assert np.array_equal(item[GOAL_IMAGE][0], dataset.real_goal[(c.episode, c.step)])
        assert c.interval_start <= c.start < c.interval_end


def test_hold_padding_stays_put_past_the_interval_end_and_keeps_the_training_key(lift_episodes, annotations):
    """interval_padding = hold: the padded labels are zero motion with the interval's last gripper command,
    the real ones unchanged; copy, the default, stays out of the training key (old predictors stay fresh)."""
    hold = GoalChunkDataset(lift_episodes, annotations, replace(TINY, interval_padding="hold"), stride=4)
    plain = GoalChunkDataset(lift_episodes, annotations, TINY, stride=4)
    padded_chunks = 0
    for cid, c in enumerate(hold.chunks):
        held, copied = hold.item(cid, edited=False), plain.item(cid, edited=False)
        pad = held["action_is_pad"]
        assert np.array_equal(pad, copied["action_is_pad"])
        assert np.array_equal(held[ACTION][~pad], copied[ACTION][~pad])
        last = lift_episodes[c.episode].actions[c.action_end - 1]
        assert (held[ACTION][pad, :6] == 0).all() and np.allclose(held[ACTION][pad, 6], last[6])
        padded_chunks += bool(pad.any() and np.abs(last[:6]).max() > 0)
    assert padded_chunks > 0  # some padded chunk did move in its last real action: the two modes differ there
    assert "interval_padding" not in TINY.training_json()
    assert replace(TINY, interval_padding="hold").training_json()["interval_padding"] == "hold"
    with pytest.raises(ValueError, match="interval_padding"):
        PredictorSettings(interval_padding="zero")


def test_the_final_tail_runs_the_last_subgoal_on_to_the_episode_end(lift_episodes, annotations):
    """final_interval_tail: the last subgoal's windows start up to the episode's end with real actions
    past its keyframe, goal still k_M; every other interval is cut at its keyframe as before."""
    settings = replace(TINY, final_interval_tail=True)
    tail = GoalChunkDataset(lift_episodes, annotations, settings, stride=4)
    plain = GoalChunkDataset(lift_episodes, annotations, TINY, stride=4)
    last_step = {e: a.transitions[-1].step for e, a in enumerate(annotations)}
    plain_keys = {(c.episode, c.start) for c in plain.chunks}
    assert plain_keys < {(c.episode, c.start) for c in tail.chunks}
    saw_past_keyframe = False
    for cid, c in enumerate(tail.chunks):
        item = tail.item(cid, edited=False)
        ep = lift_episodes[c.episode]
        end = len(ep.actions) if c.step == last_step[c.episode] else c.interval_end
        assert c.action_end == end
        n_real = min(settings.horizon, end - c.start)
        assert np.allclose(item[ACTION][:n_real], ep.actions[c.start:c.start + n_real])
        assert not item["action_is_pad"][:n_real].any() and item["action_is_pad"][n_real:].all()
        assert np.array_equal(item[GOAL_IMAGE][0], tail.real_goal[(c.episode, c.step)])
        saw_past_keyframe |= c.start + n_real > c.interval_end
        if c.step != last_step[c.episode]:
            assert (c.episode, c.start) in plain_keys
    assert saw_past_keyframe


def test_variants_pick_goals(dataset):
    rng = np.random.default_rng(0)
    gen = dataset.sample(rng, 6, "gen")
    assert torch.allclose(gen[GOAL_IMAGE], torch.full_like(gen[GOAL_IMAGE], 77 / 255))
    mix = dataset.sample(rng, 8, "mix")
    is_edited = (mix[GOAL_IMAGE] - 77 / 255).abs().amax(dim=(1, 2, 3, 4)) < 1e-6
    assert is_edited[4:].all() and not is_edited[:4].any()  # half real, half edited
    real = dataset.sample(rng, 4, "real")
    assert real[CURRENT_IMAGE].shape == (4, 1, 3, 32, 32) and real[ACTION].shape == (4, 16, 7)
    with pytest.raises(ValueError, match="unknown predictor variant"):
        dataset.chunk_ids("both")


def test_several_edited_goals_per_interval_are_all_drawn(lift_episodes, annotations):
    """Single-step edit and plan keyframe of the same transition: each sample draws one of them."""
    key = (annotations[0].episode_index, 1)
    goals = np.stack([np.full((64, 64, 3), 77, np.uint8), np.full((64, 64, 3), 99, np.uint8)])
    ds = GoalChunkDataset(lift_episodes, annotations, TINY, stride=4, edited_goals={key: goals})
    seen = ds.sample(np.random.default_rng(0), 32, "gen")[GOAL_IMAGE][:, 0, 0, 0, 0] * 255
    assert set(seen.round().int().tolist()) == {77, 99}


def test_low_passed_goals_are_the_same_in_training_and_at_inference(lift_episodes, annotations, monkeypatch):
    """goal_resolution: a fine checkerboard goal averages to flat grey, the current frame keeps its
    detail, and predict_chunk feeds the policy exactly the goal the dataset trained it on."""
    from sweet_pipeline.predictor import modeling_goal_diffusion
    from sweet_pipeline.predictor.dataset import to_policy_goals, to_policy_images

    settings = replace(TINY, goal_resolution=4)
    board = ((np.indices((64, 64)).sum(0) % 2) * 255).astype(np.uint8)[..., None].repeat(3, -1)
    key = (annotations[0].episode_index, 1)
    ds = GoalChunkDataset(lift_episodes, annotations, settings, stride=4, edited_goals={key: board})
    goal = ds.sample(np.random.default_rng(0), 4, "gen")[GOAL_IMAGE]
    assert goal.shape == (4, 1, 3, 32, 32) and (goal - 0.5).abs().max() < 0.01
    ep = lift_episodes[0]
    real = ds.real_goal[(0, 1)]
    assert np.array_equal(real, to_policy_goals(ep.images[annotations[0].transitions[0].end_frame][None], settings)[0])
    assert not np.array_equal(real, to_policy_images(ep.images[annotations[0].transitions[0].end_frame][None], 32)[0])
    assert np.array_equal(to_policy_goals(ep.images[:1], TINY), to_policy_images(ep.images[:1], 32))  # 0 = off

    seen = {}
    real_to_tensor = modeling_goal_diffusion.images_to_tensor

    def spy(images):
        seen.setdefault("calls", []).append(np.array(images))
        return real_to_tensor(images)

    monkeypatch.setattr(modeling_goal_diffusion, "images_to_tensor", spy)
    policy = GoalPolicy(*build_policy(settings, ds.stats()), settings)
    policy.predict_chunk(ep.images[:1], ep.state[:1], board, generator=torch.Generator().manual_seed(0))
    current, fed_goal = seen["calls"]
    assert np.array_equal(current[0], to_policy_images(ep.images[:1], 32)[0])
    assert np.array_equal(fed_goal[0], ds.edited_goal[(0, 1)][0])


def test_resumed_training_matches_uninterrupted(dataset, tmp_path):
    def run(steps_before_kill):
        torch.manual_seed(0)
        policy, pre, _ = build_policy(TINY, dataset.stats())
        ckpt = tmp_path / f"ckpt-{steps_before_kill}"
        if steps_before_kill:
            train_predictor(policy, pre, dataset, "mix",
                            PredictorTrainConfig(steps=steps_before_kill, batch_size=4, warmup=2, checkpoint_every=1),
                            ckpt, progress=False)
            torch.manual_seed(123)  # a new process: fresh weights, then the checkpoint restores them
            policy, pre, _ = build_policy(TINY, dataset.stats())
        summary = train_predictor(policy, pre, dataset, "mix",
                                  PredictorTrainConfig(steps=4, batch_size=4, warmup=2, checkpoint_every=1),
                                  ckpt, progress=False)
        return policy, summary

    straight, s1 = run(0)
    resumed, s2 = run(2)
    assert s2["resumed_from"] == 2 and np.allclose(s1["losses"], s2["losses"])
    for (n, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), n


def test_an_inference_only_setting_reuses_the_trained_checkpoint(dataset, tmp_path):
    """The predictor asset keys its checkpoint by ``training_json``: another chunk length or sampler
    finds the finished checkpoint and trains nothing; a setting that shapes training gets a new key."""
    inference = replace(TINY, n_action_steps=TINY.n_action_steps - 1, inference_sampler="ddpm",
                        num_inference_steps=TINY.num_inference_steps + 5)
    assert inference.training_json() == TINY.training_json() and inference.to_json() != TINY.to_json()
    assert replace(TINY, horizon=TINY.horizon // 2, n_action_steps=2).training_json() != TINY.training_json()
    cfg = PredictorTrainConfig(steps=2, batch_size=4, warmup=1, checkpoint_every=1)
    torch.manual_seed(0)
    trained, pre, _ = build_policy(TINY, dataset.stats())
    train_predictor(trained, pre, dataset, "mix", cfg, tmp_path / "ckpt", progress=False)
    torch.manual_seed(1)
    again, pre, _ = build_policy(inference, dataset.stats())
    summary = train_predictor(again, pre, dataset, "mix", cfg, tmp_path / "ckpt", progress=False)
    assert summary["resumed_from"] == 2 and again.config.n_action_steps == inference.n_action_steps
    for (n, a), (_, b) in zip(trained.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), n


def test_ema_resumes_snapshots_and_ablates(dataset, tmp_path):
    """EMA weights: resumed = uninterrupted, a snapshot sees the average then (not the raw weights),
    the returned policy carries the average, and load_raw_weights brings the raw weights back."""
    cfg = dict(batch_size=4, warmup=2, checkpoint_every=1, lr=1e-2, ema_power=0.75)

    def run(steps_before_kill):
        torch.manual_seed(0)
        policy, pre, _ = build_policy(TINY, dataset.stats())
        ckpt = tmp_path / f"ema-{steps_before_kill}"
        if steps_before_kill:
            train_predictor(policy, pre, dataset, "mix", PredictorTrainConfig(steps=steps_before_kill, **cfg), ckpt,
                            progress=False)
            torch.manual_seed(123)
            policy, pre, _ = build_policy(TINY, dataset.stats())
        seen = {}
        summary = train_predictor(policy, pre, dataset, "mix", PredictorTrainConfig(steps=4, **cfg), ckpt,
                                  progress=False, snapshot_steps={3},
                                  on_snapshot=lambda step: seen.update({step: {n: p.detach().clone() for n, p in
                                                                               policy.named_parameters()}}))
        return policy, summary, seen, ckpt

    straight, s1, seen1, ckpt = run(0)
    resumed, s2, _, _ = run(2)
    assert s2["resumed_from"] == 2 and np.allclose(s1["losses"], s2["losses"])
    for (n, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), n
    assert list(seen1) == [3] and 0 < s1["ema_decay_at_end"] < 1
    averaged = {n: p.detach().clone() for n, p in straight.named_parameters()}
    # a U-Net weight: at TINY's 28 px crop ResNet-18's feature map is 1 x 1, so the spatial softmax
    # is constant and the backbones get no gradient (their raw and averaged weights are both the init)
    name = next(n for n in averaged if n.startswith("diffusion.unet") and averaged[n].dim() > 1)
    load_raw_weights(straight, ckpt)
    raw = dict(straight.named_parameters())[name]
    assert not torch.allclose(raw, averaged[name])  # the average lags the raw weights
    assert not torch.allclose(seen1[3][name], averaged[name])  # the step-3 average, not the final one
    torch.manual_seed(123)
    no_ema, pre, _ = build_policy(TINY, dataset.stats())
    train_predictor(no_ema, pre, dataset, "mix", PredictorTrainConfig(steps=1, **{**cfg, "ema_power": 0.0}),
                    tmp_path / "plain", progress=False)
    with pytest.raises(ValueError, match="no EMA weights"):  # a non-EMA checkpoint is not resumed as one
        train_predictor(no_ema, pre, dataset, "mix", PredictorTrainConfig(steps=2, **cfg), tmp_path / "plain",
                        progress=False)
    with pytest.raises(FileNotFoundError, match="no training checkpoint"):
        load_raw_weights(no_ema, tmp_path / "nowhere")


def test_lerobot_save_load_and_samplers(dataset, tmp_path, lift_episodes):
    torch.manual_seed(0)
    policy, pre, post = build_policy(TINY, dataset.stats())
    save_predictor(tmp_path / "p", policy, pre, post, TINY)
    assert (tmp_path / "p" / "model.safetensors").exists() and (tmp_path / "p" / "config.json").exists()
    ep = lift_episodes[0]
    before = GoalPolicy(policy, pre, post, TINY)
    loaded = GoalPolicy.from_pretrained(tmp_path / "p")
    args = (ep.images[:1], ep.state[:1], ep.images[30])
    a = before.predict_chunk(*args, generator=torch.Generator().manual_seed(1))
    b = loaded.predict_chunk(*args, generator=torch.Generator().manual_seed(1))
    assert a.shape == (TINY.n_action_steps, 7) and np.allclose(a, b, atol=1e-5)
    loaded.set_sampler("ddpm")
    assert loaded.policy.diffusion.num_inference_steps == 100
    c = loaded.predict_chunk(*args, generator=torch.Generator().manual_seed(1))
    assert np.isfinite(c).all() and not np.allclose(c, b)
    with pytest.raises(FileNotFoundError, match="not a saved predictor"):
        GoalPolicy.from_pretrained(tmp_path)


def test_positive_state_normalisation_feeds_the_unet_states_in_0_2_and_round_trips(lift_episodes, annotations,
                                                                                      tmp_path):
    """state_normalisation = positive: lerobot's own preprocessor maps the training states' min to 0 and max
    to 2 (the U-Net's FiLM conditioning starts with a Mish, nearly flat below 0); mean_std leaves about half
    of them negative; the saved predictor normalises a live state the same way."""
    from sweet_pipeline.predictor.configuration_goal_diffusion import STATE

    states = np.concatenate([e.state for e in lift_episodes])
    normalised = {}
    for mode in ("mean_std", "positive"):
        settings = replace(TINY, state_normalisation=mode)
        data = GoalChunkDataset(lift_episodes, annotations, settings, stride=4)
        _, pre, _ = build_policy(settings, data.stats())
        batch = data.sample(np.random.default_rng(0), 64, "real")
        normalised[mode] = pre(batch)[STATE]
        whole = pre({**batch, STATE: torch.as_tensor(states, dtype=torch.float32)[:, None]})[STATE]
        if mode == "positive":
            assert float(whole.min()) == pytest.approx(0, abs=1e-4) and float(whole.max()) == pytest.approx(2, abs=1e-3)
            assert torch.allclose(whole.amin(0), torch.zeros(1, states.shape[1]), atol=1e-4)
    assert float((normalised["mean_std"] < -0.1).float().mean()) > 0.2  # what the Mish would flatten
    assert float(normalised["positive"].min()) >= 0 and float(normalised["positive"].max()) <= 2 + 1e-3
    settings = replace(TINY, state_normalisation="positive")
    data = GoalChunkDataset(lift_episodes, annotations, settings, stride=4)
    torch.manual_seed(0)
    policy, pre, post = build_policy(settings, data.stats())
    save_predictor(tmp_path / "p", policy, pre, post, settings)
    loaded = GoalPolicy.from_pretrained(tmp_path / "p")
    assert loaded.settings.state_normalisation == "positive"
    live = torch.as_tensor(lift_episodes[0].state[:1], dtype=torch.float32)[None]
    assert torch.allclose(loaded.pre({**batch, STATE: live})[STATE], pre({**batch, STATE: live})[STATE])


def test_a_cut_backbone_has_a_finer_map_and_round_trips(dataset, tmp_path, lift_episodes):
    cut = replace(TINY, backbone_stages=3)
    torch.manual_seed(0)
    policy, pre, post = build_policy(cut, dataset.stats())
    for encoder in policy.diffusion.rgb_encoder:
        # 32 px: layer3 leaves 2 x 2 at 256 channels where layer4 left 1 x 1 at 512
        assert encoder.pool._in_c == 256 and encoder.pool._in_h == encoder.pool._in_w == 2
    full, _, _ = build_policy(TINY, dataset.stats())
    assert sum(p.numel() for p in policy.parameters()) < sum(p.numel() for p in full.parameters()) / 2
    save_predictor(tmp_path / "cut", policy, pre, post, cut)
    loaded = GoalPolicy.from_pretrained(tmp_path / "cut")
    assert loaded.settings.backbone_stages == 3
    ep = lift_episodes[0]
    args = (ep.images[:1], ep.state[:1], ep.images[30])
    a = GoalPolicy(policy, pre, post, cut).predict_chunk(*args, generator=torch.Generator().manual_seed(1))
    b = loaded.predict_chunk(*args, generator=torch.Generator().manual_seed(1))
    assert np.allclose(a, b, atol=1e-5)
    # the same weights under settings that claim the whole backbone are refused, not half loaded
    import json

    settings_file = tmp_path / "cut" / "sweet_predictor.json"
    raw = json.loads(settings_file.read_text())
    raw["settings"]["backbone_stages"] = 4
    settings_file.write_text(json.dumps(raw))
    from sweet_pipeline.errors import InputError

    mismatch = r"(?s)model\.safetensors.*do not fit.*(size mismatch|Missing key|Unexpected key)"
    with pytest.raises(InputError, match=mismatch):
        GoalPolicy.from_pretrained(tmp_path / "cut")
    with pytest.raises(ValueError, match="from a ResNet only"):
        replace(TINY, backbone_stages=3, vision_backbone="efficientnet_b0")


def test_an_early_fused_goal_encoder_trains_round_trips_and_reads_the_goal(dataset, tmp_path, lift_episodes):
    """goal_fusion = "early": one ResNet over the 6-channel stack of frame and goal (with the cut
    backbone), a conditioning as wide as two encoders', fewer weights, strict save/load, and a chunk
    that changes with the goal."""
    from sweet_pipeline.predictor.early_fusion import EarlyFusionDiffusionModel

    fused = replace(TINY, goal_fusion="early", backbone_stages=3)
    torch.manual_seed(0)
    policy, pre, post = build_policy(fused, dataset.stats())
    assert isinstance(policy.diffusion, EarlyFusionDiffusionModel)
    (encoder,) = policy.diffusion.rgb_encoder
    assert encoder.backbone[0].in_channels == 6 and encoder.pool._out_c == 2 * TINY.spatial_softmax_num_keypoints
    assert encoder.feature_dim == 4 * TINY.spatial_softmax_num_keypoints
    separate, _, _ = build_policy(replace(TINY, backbone_stages=3), dataset.stats())
    assert sum(p.numel() for p in policy.parameters()) < sum(p.numel() for p in separate.parameters())
    cfg = PredictorTrainConfig(steps=3, batch_size=4, lr=1e-3, checkpoint_every=3)
    out = train_predictor(policy, pre, dataset, "real", cfg, tmp_path / "ckpt", progress=False)
    assert np.isfinite(out["losses"]).all()
    save_predictor(tmp_path / "fused", policy, pre, post, fused)
    loaded = GoalPolicy.from_pretrained(tmp_path / "fused")
    assert loaded.settings.goal_fusion == "early"
    ep = lift_episodes[0]
    chunk = lambda p, goal: p.predict_chunk(ep.images[:1], ep.state[:1], goal,  # noqa: E731
                                            generator=torch.Generator().manual_seed(1))
    a = chunk(GoalPolicy(policy, pre, post, fused), ep.images[30])
    assert np.allclose(a, chunk(loaded, ep.images[30]), atol=1e-5)
    assert not np.allclose(a, chunk(loaded, np.zeros_like(ep.images[30])), atol=1e-4)
    # fused weights under settings that say separate encoders are refused, not half loaded
    import json

    from sweet_pipeline.errors import InputError

    settings_file = tmp_path / "fused" / "sweet_predictor.json"
    raw = json.loads(settings_file.read_text())
    raw["settings"]["goal_fusion"] = "separate"
    settings_file.write_text(json.dumps(raw))
    with pytest.raises(InputError, match=r"(?s)do not fit"):
        GoalPolicy.from_pretrained(tmp_path / "fused")


def test_the_auxiliary_state_loss_reads_sim_labels_trains_the_encoder_and_round_trips(lift_episodes, annotations,
                                                                                   tmp_path):
    """aux_state_weight: each chunk's labels are the object now and the end effector, object and fingers
    at its goal keyframe; the loss reaches the image encoder (same init and batches, other weights after
    two steps) and falls as the head learns; the head and its standardisation save and load strictly; a
    recorded episode without object poses is refused by name."""
    from sweet_pipeline.data.schema import EpisodeFormatError, finger_opening
    from sweet_pipeline.predictor.configuration_goal_diffusion import AUX_STATE, AUX_STATE_NAMES

    # two stages leave a 4 x 4 map at 32 px (all four leave 1 x 1, where the spatial softmax passes no
    # gradient back to the ResNet at all)
    base = replace(TINY, backbone_stages=2)
    settings = replace(base, aux_state_weight=1.0)
    ds = GoalChunkDataset(lift_episodes, annotations, settings, stride=4)
    for cid in (0, len(ds.chunks) // 2, len(ds.chunks) - 1):
        c, ep = ds.chunks[cid], lift_episodes[ds.chunks[cid].episode]
        k = c.interval_end
        want = np.concatenate([ep.object_pos[c.start], ep.eef_pos[k], ep.object_pos[k],
                               [finger_opening(ep.gripper_qpos[k])]])
        assert np.allclose(ds.item(cid, edited=False)[AUX_STATE], want, atol=1e-6)
    assert ds.sample(np.random.default_rng(0), 4, "real")[AUX_STATE].shape == (4, len(AUX_STATE_NAMES))

    # the same chunks without labels: the same batches, so the plain arm differs only by the loss
    plain_ds = GoalChunkDataset(lift_episodes, annotations, base, stride=4)

    def trained(s, steps, directory, data=ds):
        torch.manual_seed(0)
        policy, pre, post = build_policy(s, data.stats())
        cfg = PredictorTrainConfig(steps=steps, batch_size=8, lr=1e-3, checkpoint_every=steps)
        return policy, pre, post, train_predictor(policy, pre, data, "real", cfg, directory, progress=False)

    plain, *_ = trained(base, 2, tmp_path / "plain", plain_ds)
    aux, *_, out = trained(settings, 2, tmp_path / "aux2")
    # a policy without the head on a dataset with labels is refused, not trained without the loss
    torch.manual_seed(0)
    headless, headless_pre, _ = build_policy(base, plain_ds.stats())
    with pytest.raises(ValueError, match="auxiliary state head"):
        train_predictor(headless, headless_pre, ds, "real", PredictorTrainConfig(steps=1, batch_size=4),
                        tmp_path / "mismatch", progress=False)
    assert len(out["aux_state_losses"]) == 2 and np.isfinite(out["aux_state_losses"]).all()
    conv = lambda p: p.diffusion.rgb_encoder[0].backbone[0].weight  # noqa: E731
    assert not torch.allclose(conv(plain), conv(aux))
    policy, pre, post, out = trained(settings, 60, tmp_path / "aux60")
    losses = out["aux_state_losses"]
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:5])
    head = policy.diffusion.aux_state_head
    assert torch.allclose(head.target_mean, ds.stats()[AUX_STATE]["mean"])
    save_predictor(tmp_path / "saved", policy, pre, post, settings)
    loaded = GoalPolicy.from_pretrained(tmp_path / "saved")
    assert torch.allclose(loaded.policy.diffusion.aux_state_head.target_std, head.target_std)
    assert torch.allclose(loaded.policy.diffusion.aux_state_head.linear.weight, head.linear.weight)
    recorded = replace(lift_episodes[0], object_pos=None)
    with pytest.raises(EpisodeFormatError, match="object_pos"):
        GoalChunkDataset([recorded], annotations[:1], settings, stride=4)


def test_one_closed_loop_trial(dataset, lift_sim, tmp_path):
    import cv2

    from sweet_pipeline.evaluation.closed_loop import run_trial

    torch.manual_seed(0)
    policy = GoalPolicy(*build_policy(TINY, dataset.stats()), TINY)
    video = tmp_path / "trial.mp4"
    result = run_trial(lift_sim, policy, seed=900_001, target="real", video=video)
    assert result.steps == sum(lift_sim.spec.subgoal_step_budgets) or result.success
    assert len(result.endpoint_sq_errors) == 1 and result.endpoint_sq_errors[0] >= 0
    assert result.expert_success
    # where it ended: the gripper-object gap of the sim's last state, and the object's highest rise
    end = lift_sim.observation()
    gap = np.linalg.norm(end["robot0_eef_pos"] - end[lift_sim.spec.object_obs[0]])
    assert result.end_gripper_object_m == pytest.approx(gap, abs=1e-6)
    start_z = lift_sim.reset(900_001)[lift_sim.spec.object_obs[0]][2]
    assert result.object_lift_m >= end[lift_sim.spec.object_obs[0]][2] - start_z - 0.005
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    assert ok and frame.shape == (64, 128, 3)  # camera | target keyframe


def test_a_trial_from_a_recorded_demo_the_authors_protocol(dataset, lift_sim, lift_episodes):
    """Reset, restore the demo's first state, warm up: the trial starts where the demo did (up to the
    zero-action warm-up) and is scored against the demo's own keyframes."""
    from sweet_pipeline.evaluation.closed_loop import demo_reference, run_trial
    from sweet_pipeline.sim.rollout import warm_up

    demo = lift_episodes[1]
    reference = demo_reference(lift_sim, demo, 7)
    assert reference.seed == 7 and len(reference.keyframes) == 3
    np.testing.assert_array_equal(reference.keyframe_eef[0], demo.eef_pos[0])
    obs = warm_up(lift_sim, 123, demo.sim_states[0])  # any reset seed: the demo's state replaces it
    cube = np.asarray(obs["cube_pos"])
    assert np.linalg.norm(cube[:2] - demo.object_pos[0][:2]) < 1e-3
    torch.manual_seed(0)
    policy = GoalPolicy(*build_policy(TINY, dataset.stats()), TINY)
    result = run_trial(lift_sim, policy, seed=7, target="real", reference=reference,
                       initial_state=demo.sim_states[0])
    assert result.seed == 7 and len(result.endpoint_sq_errors) == 1 and result.expert_success


def test_evaluate_starts_trials_from_a_datasets_held_out_demos(dataset, lift_episodes, tmp_path):
    """What closed_loop_eval runs for a robomimic source: the "seeds" are held-out demo indices."""
    from sweet_pipeline.data.lerobot_io import update_sweet_meta, write_episodes
    from sweet_pipeline.evaluation.closed_loop import TrialSpec, evaluate

    torch.manual_seed(0)
    policy, pre, post = build_policy(TINY, dataset.stats())
    save_predictor(tmp_path / "p", policy, pre, post, TINY)
    demos = tmp_path / "demos"
    write_episodes(lift_episodes, demos, repo_id="t/demos", task_text="Lift the red cube.", progress=False)
    update_sweet_meta(demos, splits=["train", "heldout"])
    results = evaluate("lift", 64, {"mix": str(tmp_path / "p")}, [1], lambda s: [TrialSpec("mix", "real")],
                       workers=1, demo_dataset=demos)
    assert [(r["seed"], r["target"]) for r in results] == [(1, "real")] and "excluded" not in results[0]


def test_seed_plans_round_trip_and_feed_the_trials(dataset, tmp_path):
    """What evaluation_plans stores and every closed-loop partition reads: a seed's reference survives the
    round trip exactly, trials run from it, a generated target without its plan is refused, and a damaged
    index names the file, the seed and the field."""
    import json

    from sweet_pipeline.errors import InputError
    from sweet_pipeline.evaluation.closed_loop import (
        TrialSpec,
        evaluate,
        load_seed_plans,
        prepare_plans,
        save_seed_plans,
    )

    torch.manual_seed(0)
    policy, pre, post = build_policy(TINY, dataset.stats())
    save_predictor(tmp_path / "p", policy, pre, post, TINY)
    prepared = prepare_plans("lift", 64, [910_000], [], None, workers=1)
    (tmp_path / "plans").mkdir()
    save_seed_plans(tmp_path / "plans", prepared)
    loaded = load_seed_plans(tmp_path / "plans")
    a, b = prepared[910_000].reference, loaded[910_000].reference
    assert np.array_equal(a.keyframes, b.keyframes) and np.allclose(a.keyframe_eef, b.keyframe_eef)
    assert a.annotation == b.annotation and a.expert_success == b.expert_success
    (result,) = evaluate("lift", 64, {"mix": str(tmp_path / "p")}, [910_000], lambda s: [TrialSpec("mix", "real")],
                         workers=1, prepared=loaded)
    assert result["seed"] == 910_000 and len(result["endpoint_sq_errors"]) == 1
    with pytest.raises(ValueError, match="no one-shot plan with expert cues"):
        evaluate("lift", 64, {"mix": str(tmp_path / "p")}, [910_000], lambda s: [TrialSpec("mix", "generated")],
                 workers=1, prepared=loaded)
    index_path = tmp_path / "plans" / "seed_plans.json"
    index = json.loads(index_path.read_text())
    del index[0]["keyframe_eef"]
    index_path.write_text(json.dumps(index))
    with pytest.raises(InputError, match=r"seed_plans.json: episode 910000: field .*keyframe_eef"):
        load_seed_plans(tmp_path / "plans")


def test_wilson_interval_and_table():
    lo, hi = wilson_interval(46, 50)
    assert lo == pytest.approx(0.8114, abs=1e-3) and hi == pytest.approx(0.9683, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    # exactly 1 at 100 %: in floats 50/50 gave 0.99999..., a negative error bar that crashed the report
    assert wilson_interval(50, 50)[1] == 1.0 and wilson_interval(0, 50)[0] == 0.0
    from sweet_pipeline.evaluation.report import bar_plot

    full = {"variant": "mix", "target": "generated", "success_rate": 1.0}
    full["ci_low"], full["ci_high"] = wilson_interval(50, 50)
    assert bar_plot([full], "lift").startswith(b"\x89PNG")
    rows = success_table([{"task": "lift", "variant": "mix", "target": "real", "mode": "one-shot", "success": s,
                           "endpoint_mse": 1e-4, "seconds": 1.0, "seed": i} for i, s in enumerate([1, 0, 1, 1])])
    assert rows[0]["trials"] == 4 and rows[0]["successes"] == 3 and rows[0]["success_rate"] == 0.75
    assert rows[0]["failed_never_lifted"] is None  # trials recorded before the lift was
    lifts = [0.0, 0.05, 0.1, 0.019]
    rows = success_table([{"task": "can", "variant": "real", "target": "real", "mode": "one-shot", "success": s,
                           "endpoint_mse": 1e-4, "seconds": 1.0, "seed": i, "object_lift_m": h}
                          for i, (s, h) in enumerate(zip([0, 0, 1, 0], lifts))])
    assert (rows[0]["failed_never_lifted"], rows[0]["failed_after_lift"]) == (2, 1)


def test_edit_filter_keeps_truth_and_rejects_copies(lift_sim, lift_episodes, annotations):
    from sweet_pipeline.evaluation.edit_filter import FilterThresholds, apply_thresholds, score_edits
    from sweet_pipeline.evaluation.probe import ProbeConfig, TaskStateProbe, probe_labels

    ep, ann = lift_episodes[0], annotations[0]
    tr = ann.transitions[0]  # the grasp: the arm moves a long way
    src, tgt = ep.images[tr.start_frame][None], ep.images[tr.end_frame][None]
    lab = probe_labels(ep, lift_sim.camera_matrix(), 64)
    probe = TaskStateProbe(ProbeConfig(image_size=64)).eval()
    # the probe is untrained here; judge only the pixel tests
    th = FilterThresholds(gripper_px_max=10, object_px_max=10, require_gripper_state=False)
    args = (src, tgt, lab["points"][[tr.end_frame]], lab["closed"][[tr.end_frame]], probe,
            lab["points"][[tr.start_frame]], th)
    truth = apply_thresholds(score_edits(tgt, *args), th)[0]
    copy = apply_thresholds(score_edits(src, *args), th)[0]
    noise = apply_thresholds(score_edits(np.random.default_rng(0).integers(0, 255, tgt.shape, np.uint8), *args), th)[0]
    assert not any(truth.values())
    assert copy["robot_inconsistency"] and not copy["background_distortion"]
    assert noise["background_distortion"]
    # the robot test is relative to the unedited frame: an arm halfway there is a quarter of the copy's error
    halfway = ((src.astype(np.float32) + tgt) / 2).round().astype(np.uint8)
    score = score_edits(halfway, *args)[0]
    assert score["robot_region_ratio"] == pytest.approx(0.25, abs=0.03)
    assert not apply_thresholds([score], th)[0]["robot_inconsistency"]
    assert score_edits(src, *args)[0]["robot_region_ratio"] == pytest.approx(1.0)


def test_profiles_set_the_crop_and_the_paper_matrix():
    """The crop reaches lerobot's config (cpu: none, measured; paper: lerobot's random crop), and the
    paper profile asks for the full Table 2 matrix."""
    from resources import load_profile
    from sweet_pipeline.predictor.configuration_goal_diffusion import make_diffusion_config

    cpu = make_diffusion_config(load_profile("cpu").predictor.build())
    assert cpu.crop_shape is None
    paper_profile = load_profile("paper")
    paper = make_diffusion_config(paper_profile.predictor.build())
    side = paper_profile.predictor.image_size
    assert paper.crop_shape == (int(side * 0.9), int(side * 0.9)) and paper.crop_is_random
    assert paper_profile.predictor_tasks == ["lift", "can", "square"] and paper_profile.eval_trials == 200


def test_reusable_results_answer_the_same_trials_and_leave_the_rest():
    from sweet_pipeline.evaluation.closed_loop import TrialSpec, merge_results, reusable_results

    def plan(seed):
        return [TrialSpec("mix", "generated", "one-shot", video=seed == 1), TrialSpec("real", "real")]

    previous = [{"seed": 1, "variant": "mix", "target": "generated", "mode": "one-shot", "video": "v/1.mp4", "s": 1},
                {"seed": 1, "variant": "real", "target": "real", "mode": "one-shot", "video": None, "s": 2},
                {"seed": 2, "variant": "mix", "target": "generated", "mode": "one-shot", "video": "v/2.mp4", "s": 3},
                {"seed": 3, "excluded": "no reference: the expert never grasped"}]
    reused, to_run = reusable_results(previous, [1, 2, 3, 4], plan)
    assert [r.get("s") for r in reused] == [1, 2, None]  # seed 2's mix trial had a video the plan does not ask for
    assert reused[-1]["excluded"]  # an excluded seed stays excluded
    assert {s: [(t.variant, t.target) for t in specs] for s, specs in to_run.items()} == {
        2: [("mix", "generated"), ("real", "real")], 4: [("mix", "generated"), ("real", "real")]}
    merged = merge_results(reused, [{"seed": 0, "variant": "mix", "target": "real", "mode": "one-shot"}])
    assert [r["seed"] for r in merged] == [0, 1, 1, 3]


@pytest.mark.parametrize("task", ["can", "square"])
def test_a_tiny_pick_and_place_predictor_runs_the_loop(task, tmp_path):
    """Can and Square through the same path as Lift: one expert demo, a few training steps, one trial
    through ``evaluate`` with the scripted budgets (the expert's subgoals fit them; the authors' 64 do not)."""
    from sweet_pipeline.evaluation.closed_loop import TrialSpec, evaluate
    from sweet_pipeline.sim.env import make_env
    from sweet_pipeline.sim.rollout import render_episode, run_expert
    from sweet_pipeline.tasks import get_task_spec

    sim = make_env(get_task_spec(task), 64)
    try:
        episode, ok = run_expert(sim, 1000)
        assert ok
        render_episode(sim, episode)
        annotation = annotate_from_phases(sim.spec, episode, 0, sim.camera_matrix(), sim.image_size)
    finally:
        sim.close()
    data = GoalChunkDataset([episode], [annotation], TINY, stride=8)
    assert {c.step for c in data.chunks} == {1, 2, 3}
    torch.manual_seed(0)
    policy, pre, post = build_policy(TINY, data.stats())
    train_predictor(policy, pre, data, "real", PredictorTrainConfig(steps=2, batch_size=4), tmp_path / "ckpt",
                    progress=False)
    save_predictor(tmp_path / "policy", policy, pre, post, TINY)
    results = evaluate(task, 64, {"real": str(tmp_path / "policy")}, [900_002], lambda s: [TrialSpec("real", "real")],
                       workers=1)
    (result,) = results
    budgets = get_task_spec(task).step_budgets(scripted=True)
    assert result["task"] == task and result["cues"] == "expert" and result["expert_success"]
    assert len(result["endpoint_sq_errors"]) == 2 and result["steps"] <= sum(budgets)
    assert result["steps"] == sum(budgets) or result["success"]


def test_a_wrist_camera_predictor_trains_saves_and_runs_the_loop(lift_sim, lift_episodes, annotations, tmp_path):
    """wrist_camera: a third image, robosuite's eye-in-hand view rendered from the episodes' states, in
    training batches, in the saved config, and rendered live in the closed loop; a dataset without
    those frames is refused naming the episode and the field."""
    from sweet_pipeline.data.schema import EpisodeFormatError
    from sweet_pipeline.evaluation.closed_loop import run_trial
    from sweet_pipeline.predictor.configuration_goal_diffusion import WRIST_IMAGE
    from sweet_pipeline.sim.rollout import render_wrist_views

    # 64 px and three stages: a 4 x 4 map, where TINY's 32 px leaves the spatial softmax one place to point
    settings = replace(TINY, wrist_camera=True, image_size=64, backbone_stages=3)
    episodes = [replace(e) for e in lift_episodes[:2]]
    with pytest.raises(EpisodeFormatError, match="wrist_images"):
        GoalChunkDataset(episodes, annotations[:2], settings, stride=8)
    logged = []
    episodes = render_wrist_views("lift", episodes, 64, log=logged.append, progress=False)
    assert logged == ["lift: wrist frames of 2/2 episodes rendered"]
    assert episodes[0].wrist_images.shape == (len(episodes[0]), 64, 64, 3)
    # a different view from agentview's, and it moves with the hand
    agent = episodes[0].images
    assert np.abs(episodes[0].wrist_images.astype(int) - agent.astype(int)).mean() > 10
    assert np.abs(episodes[0].wrist_images[0].astype(int) - episodes[0].wrist_images[-1].astype(int)).mean() > 5
    data = GoalChunkDataset(episodes, annotations[:2], settings, stride=8)
    batch = data.sample(np.random.default_rng(0), 4, "real")
    assert batch[WRIST_IMAGE].shape == batch[CURRENT_IMAGE].shape == (4, 1, 3, 64, 64)
    torch.manual_seed(0)
    policy, pre, post = build_policy(settings, data.stats())
    assert len(policy.diffusion.rgb_encoder) == 3
    train_predictor(policy, pre, data, "real", PredictorTrainConfig(steps=2, batch_size=4), tmp_path / "ckpt",
                    progress=False)
    save_predictor(tmp_path / "p", policy, pre, post, settings)
    loaded = GoalPolicy.from_pretrained(tmp_path / "p")
    assert loaded.settings.wrist_camera
    ep = episodes[0]
    with pytest.raises(ValueError, match="wrist="):
        loaded.predict_chunk(ep.images[:1], ep.state[:1], ep.images[30])
    # the third encoder (lerobot's image_features order) sees the wrist frame it is given
    seen = []
    loaded.policy.diffusion.rgb_encoder[2].register_forward_hook(lambda m, inputs, out: seen.append(out))
    for t in (0, -1):
        chunk = loaded.predict_chunk(ep.images[:1], ep.state[:1], ep.images[30], torch.Generator().manual_seed(1),
                                     wrist=ep.wrist_images[t:][:1])
    assert chunk.shape == (TINY.n_action_steps, 7) and len(seen) == 2 and not torch.allclose(seen[0], seen[1])
    result = run_trial(lift_sim, loaded, seed=900_001, target="real")
    assert result.steps == sum(lift_sim.spec.subgoal_step_budgets) or result.success
