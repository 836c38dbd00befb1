"""kontext-tiny: editing interface, successive plans, and kill-and-resume training."""

import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from sweet_pipeline.planner.base import ArrowCue, PlanStep, plan
from sweet_pipeline.planner.exemplars import ExemplarBank
from sweet_pipeline.planner.kontext_tiny import KontextTiny, KontextTinyConfig
from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import KontextTinyPlanner, add_lora, load_lora, save_lora
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder

TINY = dict(image_size=32, patch_size=8, num_layers=1, num_single_layers=1, num_attention_heads=2,
            attention_head_dim=16, axes_dims_rope=(4, 6, 6), text_tokens=8, num_inference_steps=2)


@pytest.fixture(scope="module")
def text_encoder():
    return MiniLMTextEncoder(max_tokens=8)


def test_untrained_model_is_the_identity_edit(text_encoder):
    """proj_out starts at zero: the residual is zero, so an untrained edit returns the source."""
    planner = KontextTinyPlanner(KontextTiny(KontextTinyConfig(**TINY)), text_encoder)
    img = np.random.default_rng(0).integers(0, 255, (2, 32, 32, 3), dtype=np.uint8)
    out = planner.edit_batch(img, ["a", "b"], [None, ArrowCue((0.1, 0.1), (0.9, 0.9), "open->closed")])
    assert np.array_equal(out, img)


def test_plan_edits_each_generated_keyframe_in_turn(text_encoder):
    torch.manual_seed(0)
    model = KontextTiny(KontextTinyConfig(**TINY))
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    planner = KontextTinyPlanner(model, text_encoder)
    o0 = np.full((32, 32, 3), 128, dtype=np.uint8)
    steps = [PlanStep("Step1: grasp", ArrowCue((0.2, 0.2), (0.5, 0.5), "open->closed")), PlanStep("Step2: lift")]
    keyframes = plan(planner, o0, steps, seed=3)
    assert len(keyframes) == 3 and np.array_equal(keyframes[0], o0)
    assert not np.array_equal(keyframes[1], keyframes[0]) and not np.array_equal(keyframes[2], keyframes[1])
    assert all(np.array_equal(a, b) for a, b in zip(keyframes, plan(planner, o0, steps, seed=3)))  # fixed seed


def test_lora_round_trip(tmp_path, text_encoder):
    model = KontextTiny(KontextTinyConfig(**TINY))
    add_lora(model)
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(std=0.02)
    save_lora(model, tmp_path)
    base = {k: v for k, v in model.state_dict().items() if "lora" not in k}
    fresh = KontextTiny(KontextTinyConfig(**TINY))
    fresh.load_state_dict({k.replace(".base_layer", ""): v for k, v in base.items()}, strict=False)
    load_lora(fresh, tmp_path)
    img = np.random.default_rng(1).integers(0, 255, (1, 32, 32, 3), dtype=np.uint8)
    a = KontextTinyPlanner(model, text_encoder).edit_batch(img, ["x"], [None])
    b = KontextTinyPlanner(fresh, text_encoder).edit_batch(img, ["x"], [None])
    assert np.array_equal(a, b)


TRAIN_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    import numpy as np, torch
    torch.set_num_threads(1)
    from sweet_pipeline.planner.data import EditBatch
    from sweet_pipeline.planner.kontext_tiny import KontextTiny, KontextTinyConfig
    from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
    from sweet_pipeline.planner.training import TrainConfig, train_editor
    tiny = {tiny}
    ckpt, kill_at = sys.argv[1], int(sys.argv[2])
    torch.manual_seed(0)
    model = KontextTiny(KontextTinyConfig(**tiny))
    imgs = np.random.default_rng(0).integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
    def sample(rng, b):
        i = rng.integers(0, 5, b)
        return EditBatch(imgs[i], imgs[i], imgs[i + 1], ["move" if k % 2 else "lift" for k in i])
    def on_step(step):
        if step == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)  # as a session end or OOM killer would
    train_editor(model, sample, MiniLMTextEncoder(max_tokens=8), TrainConfig(steps=6, batch_size=2,
                 checkpoint_every=2, warmup=2), ckpt, progress=False, on_step=on_step)
""").format(tiny=TINY)


def test_killed_training_resumes_to_the_same_weights(tmp_path):
    script = tmp_path / "train.py"
    script.write_text(TRAIN_SCRIPT)

    def run(ckpt, kill_at):
        return subprocess.run([sys.executable, str(script), str(ckpt), str(kill_at)], capture_output=True)

    assert run(tmp_path / "straight", 0).returncode == 0
    killed = run(tmp_path / "resumed", 5)  # killed after step 5; last checkpoint at step 4
    assert killed.returncode == -signal.SIGKILL
    assert run(tmp_path / "resumed", 0).returncode == 0
    a = load_file(str(tmp_path / "straight" / "checkpoint.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "checkpoint.safetensors"))
    params = [k for k in a if k.startswith("param.")]
    assert params and all(torch.equal(a[k], b[k]) for k in params)
    assert torch.equal(a["losses"], b["losses"])


def test_user_points_make_cues_from_the_spec():
    from sweet_pipeline.planner.arrow_providers import from_user_points
    from sweet_pipeline.tasks import get_task_spec

    spec = get_task_spec("can")
    steps = from_user_points(spec, [(0.5, 0.1, 0.5, 0.6), None], ["Reach the can."])
    assert steps[0].prompt.endswith("Step1: Reach the can.") and steps[0].arrow.gripper_transition == "open->closed"
    assert steps[1].arrow is None and steps[1].prompt == spec.subtask_prompt(2)
    assert steps[2].arrow is None
    circle = from_user_points(spec, [None, None, (0.7, 0.5, 0.705, 0.5)])[2].arrow
    assert circle.cue == "circle" and circle.gripper_transition == "closed->open"
    with pytest.raises(ValueError, match="plans 3 keyframes"):
        from_user_points(spec, [None] * 4)
    # the arrow's colour: the gripper state at its end, the start from the spec (a grasp drawn "stay open")
    recoloured = from_user_points(spec, [(0.5, 0.1, 0.5, 0.6), (0.5, 0.6, 0.2, 0.6)], end_states=["open", None])
    assert [s.arrow.gripper_transition for s in recoloured[:2]] == ["open->open", "closed->closed"]
    with pytest.raises(ValueError, match="'open' or 'closed'"):
        from_user_points(spec, [(0.5, 0.1, 0.5, 0.6)], end_states=["shut"])


def test_latent_mode_edits_autoencoder_latents_and_round_trips(tmp_path, text_encoder):
    """Latent mode (FLUX's layout on the small autoencoder): the untrained edit is still the source
    exactly (the decoded change cancels), the autoencoder trains in the shared resumable loop without
    text, and the base weights saved with it load back to the same edits."""
    from sweet_pipeline.planner.data import EditBatch
    from sweet_pipeline.planner.kontext_tiny.autoencoder_kontext_tiny import TinyAutoencoder, TinyAutoencoderConfig
    from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import load_base, save_base
    from sweet_pipeline.planner.training import TrainConfig, train_editor

    torch.manual_seed(0)
    imgs = np.random.default_rng(0).integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
    ae = TinyAutoencoder(TinyAutoencoderConfig(latent_channels=4, width=8, crop=16, downsample=4))
    summary = train_editor(ae, lambda rng, b: EditBatch(imgs[:b], imgs[:b], imgs[1:b + 1], [""] * b), None,
                           TrainConfig(steps=3, batch_size=2, warmup=1, checkpoint_every=3), tmp_path / "ae",
                           progress=False)
    assert summary["steps_done"] == 3 and np.isfinite(summary["losses"]).all()
    config = KontextTinyConfig(**{**TINY, "patch_size": 2, "latent_channels": 4, "autoencoder": ae.config.to_dict()})
    assert config.tokens_per_image == 16  # 32 px / 4 (autoencoder) / 2 (patch), squared
    model = KontextTiny(config)
    model.autoencoder.load_state_dict(ae.state_dict())
    assert not any(p.requires_grad for p in model.autoencoder.parameters())
    planner = KontextTinyPlanner(model, text_encoder)
    assert np.array_equal(planner.edit_batch(imgs[:2], ["a", "b"], [None, None]), imgs[:2])
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    edited = planner.edit_batch(imgs[:2], ["a", "b"], [None, None])
    assert not np.array_equal(edited, imgs[:2])
    (tmp_path / "base").mkdir()
    save_base(model, tmp_path / "base")
    again = KontextTinyPlanner(load_base(tmp_path / "base"), text_encoder).edit_batch(imgs[:2], ["a", "b"],
                                                                                     [None, None])
    assert np.array_equal(edited, again)


def test_exemplar_bank_retrieves_the_nearest_same_prompt_keyframe(tmp_path):
    rng = np.random.default_rng(0)
    sources = rng.integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    targets = rng.integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    bank = ExemplarBank(sources, targets, ["grasp", "grasp", "lift", "lift"], episodes=[0, 1, 0, 1])
    query = np.stack([sources[1], sources[0], sources[1]]).astype(np.int16)
    query = np.clip(query + rng.integers(-3, 4, query.shape), 0, 255).astype(np.uint8)
    # the third frame looks like exemplar 1 (a "grasp" one) but asks for "lift": only lift exemplars qualify
    out = bank.nearest(query, ["grasp", "grasp", "lift"])
    assert np.array_equal(out[0], targets[1]) and np.array_equal(out[1], targets[0])
    assert any(np.array_equal(out[2], targets[k]) for k in (2, 3))
    # editing episode 1's own transition: its exemplar is left out, episode 0's is the only one left
    assert np.array_equal(bank.nearest(sources[1:2], ["grasp"], exclude_episodes=[1])[0], targets[0])
    with pytest.raises(ValueError, match="no training transition with the prompt 'place'"):
        bank.nearest(query[:1], ["place"])
    bank.save(tmp_path, 0.3)
    loaded, strength, _ = ExemplarBank.load(tmp_path)
    assert strength == 0.3 and loaded.prompts == bank.prompts and np.array_equal(loaded.targets, targets)
    assert loaded.episodes.tolist() == [0, 1, 0, 1]


def test_cue_aware_retrieval_follows_the_cue_end_point(tmp_path):
    """With a cue radius, only exemplars ending near the cue's end compete; the frame picks among them.
    Without a cue (language only) the frame alone decides, as before."""
    rng = np.random.default_rng(1)
    sources = rng.integers(0, 255, (4, 16, 16, 3), dtype=np.uint8)
    targets = rng.integers(0, 255, (4, 16, 16, 3), dtype=np.uint8)
    ends = np.array([[0.2, 0.2], [0.8, 0.8], [0.25, 0.2], [0.8, 0.75]], np.float32)
    bank = ExemplarBank(sources, targets, ["grasp"] * 4, episodes=[0, 1, 2, 3], end_points=ends)
    frame = sources[1:2]  # looks exactly like exemplar 1 (which ends at 0.8, 0.8)
    assert np.array_equal(bank.nearest(frame, ["grasp"])[0], targets[1])
    # a cue pointing at the top left: exemplars 0 and 2 end there; 1 is out whatever the frame says
    out = bank.nearest(frame, ["grasp"], cue_end_points=[(0.2, 0.2)], cue_radius=0.06)[0]
    assert any(np.array_equal(out, targets[k]) for k in (0, 2))
    # a tight radius keeps only the exemplar closest to the cue
    assert np.array_equal(bank.nearest(frame, ["grasp"], cue_end_points=[(0.26, 0.2)], cue_radius=1e-6)[0],
                          targets[2])
    assert np.array_equal(bank.nearest(frame, ["grasp"], cue_end_points=[None], cue_radius=0.06)[0], targets[1])
    bank.save(tmp_path, 0.3, cue_radius=0.05)
    loaded, strength, radius = ExemplarBank.load(tmp_path)
    assert (strength, radius) == (0.3, 0.05) and np.allclose(loaded.end_points, ends)
    plain = ExemplarBank(sources, targets, ["grasp"] * 4)
    with pytest.raises(ValueError, match="needs the exemplars' end points"):
        plain.nearest(frame, ["grasp"], cue_end_points=[(0.2, 0.2)], cue_radius=0.05)


def test_cue_aware_retrieval_keeps_the_cue_colour_when_the_bank_has_it(tmp_path):
    """Exemplars carry their end gripper state: a cue whose colour ends open retrieves among the exemplars
    that end open (e.g. counterfactual keyframes), closed among those that end closed; a colour no exemplar
    of the prompt has leaves the choice to the end point and the frame. The states survive save and load."""
    rng = np.random.default_rng(4)
    sources = rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    targets = rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    ends = np.array([[0.2, 0.2], [0.22, 0.2], [0.8, 0.8]], np.float32)
    bank = ExemplarBank(sources, targets, ["grasp", "grasp", "lift"], episodes=[0, 1, 2], end_points=ends,
                        end_closed=[True, False, True])
    near = dict(cue_end_points=[(0.2, 0.2)], cue_radius=0.1)
    assert np.array_equal(bank.nearest(sources[:1], ["grasp"], **near, cue_end_closed=[False])[0], targets[1])
    assert np.array_equal(bank.nearest(sources[1:2], ["grasp"], **near, cue_end_closed=[True])[0], targets[0])
    # "lift" has no exemplar ending open: the end point and the frame decide
    assert np.array_equal(bank.nearest(sources[:1], ["lift"], **near, cue_end_closed=[False])[0], targets[2])
    bank.save(tmp_path, 0.3, cue_radius=0.1)
    assert ExemplarBank.load(tmp_path)[0].end_closed.tolist() == [True, False, True]


def test_retrieval_init_starts_the_flow_from_the_exemplar(tmp_path, text_encoder):
    """An untrained model predicts the source (zero residual), so the last Euler step lands on it whatever
    the start; a model with a non-zero residual lands elsewhere when the start changes, and the planner
    stored with a bank picks retrieval up from the LoRA directory."""
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8)
    bank = ExemplarBank(rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
                        rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8), ["a", "b"])
    untrained = KontextTinyPlanner(KontextTiny(KontextTinyConfig(**TINY)), text_encoder, exemplars=bank,
                                   retrieval_strength=0.5)
    assert np.array_equal(untrained.edit_batch(img, ["a", "b"], [None, None]), img)
    torch.manual_seed(0)
    model = KontextTiny(KontextTinyConfig(**TINY))
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    from_noise = KontextTinyPlanner(model, text_encoder).edit_batch(img, ["a", "b"], [None, None])
    retrieved = KontextTinyPlanner(model, text_encoder, exemplars=bank, retrieval_strength=0.5)
    assert not np.array_equal(retrieved.edit_batch(img, ["a", "b"], [None, None]), from_noise)
    with pytest.raises(ValueError, match="needs an exemplar bank"):
        KontextTinyPlanner(model, text_encoder, retrieval_strength=0.3)
    with pytest.raises(ValueError, match="strength must be in"):
        model.sample(*[torch.zeros(1, 3, 32, 32)] * 2, *text_encoder(["a"]), strength=0.0)
    add_lora(model)
    save_lora(model, tmp_path)
    bank.save(tmp_path, 0.5)
    from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import save_base
    base_dir = tmp_path / "base"
    base_dir.mkdir()
    save_base(KontextTiny(KontextTinyConfig(**TINY)), base_dir)
    loaded = KontextTinyPlanner.from_pretrained(base_dir, tmp_path)
    assert loaded.retrieval_strength == 0.5 and len(loaded.exemplars) == 2
    assert KontextTinyPlanner.from_pretrained(base_dir, tmp_path, retrieval_strength=0.0).retrieval_strength == 0.0



def test_the_kept_gripper_window_shows_the_retrieved_keyframe_at_the_cue_end_and_travels_with_the_lora(
        tmp_path, text_encoder):
    """With ``keep_retrieved_gripper_px`` the edit shows the keyframe retrieved for the cue in a square around the
    cue's end (the cue colour's gripper state lives there), blended over its outer quarter, and is the plain edit
    elsewhere and for a frame without a cue. The window is saved with the bank and loaded with the planner."""
    from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import keep_window, save_base

    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8)
    ends = np.array([[0.25, 0.25], [0.75, 0.75]], np.float32)
    bank = ExemplarBank(rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
                        rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8), ["a", "a"], episodes=[0, 1],
                        end_points=ends)
    torch.manual_seed(0)
    model = KontextTiny(KontextTinyConfig(**TINY))
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    plain = KontextTinyPlanner(model, text_encoder, exemplars=bank, retrieval_strength=0.5, cue_retrieval_radius=0.1)
    kept = plain.with_kept_gripper(8)
    cues = [ArrowCue((0.5, 0.5), (0.75, 0.75), "open->closed"), None]
    a, b = plain.edit_batch(img, ["a", "a"], cues), kept.edit_batch(img, ["a", "a"], cues)
    target = bank.targets[1]  # the exemplar ending at the cue's end
    assert np.array_equal(b[0, 21:27, 21:27], target[21:27, 21:27])  # the inner window: the retrieved keyframe
    assert np.array_equal(b[0, :16], a[0, :16]) and np.array_equal(b[1], a[1])  # elsewhere, and uncued: the edit
    assert not np.array_equal(a[0, 21:27, 21:27], target[21:27, 21:27])
    blend = keep_window(np.zeros((1, 32, 32, 3), np.uint8), np.full((1, 32, 32, 3), 200, np.uint8), [(0.5, 0.5)], 8)
    assert blend[0, 16, 16, 0] == 200 and blend[0, 16, 27, 0] == 0 and 0 < blend[0, 16, 19, 0] < 200
    with pytest.raises(ValueError, match="keep_retrieved_gripper_px"):
        plain.with_kept_gripper(-1)
    add_lora(model)
    save_lora(model, tmp_path)
    bank.save(tmp_path, 0.5, cue_radius=0.1, keep_gripper_px=8)
    base_dir = tmp_path / "base"
    base_dir.mkdir()
    save_base(KontextTiny(KontextTinyConfig(**TINY)), base_dir)
    loaded = KontextTinyPlanner.from_pretrained(base_dir, tmp_path)
    assert loaded.keep_retrieved_gripper_px == 8 and loaded.keep_window_on == "cue"
    bank.save(tmp_path, 0.5, cue_radius=0.1, keep_gripper_px=8, keep_window_on="retrieved")  # the centre travels too
    assert KontextTinyPlanner.from_pretrained(base_dir, tmp_path).keep_window_on == "retrieved"
    bank.save(tmp_path, 0.5, cue_radius=0.1)  # a bank saved without a window plans without one
    assert KontextTinyPlanner.from_pretrained(base_dir, tmp_path).keep_retrieved_gripper_px == 0

def test_anchor_on_init_edits_the_retrieved_keyframe_and_travels_with_the_lora(tmp_path, text_encoder):
    """With ``anchor_on_init`` an untrained model's retrieval-initialised edit returns the retrieved
    keyframe (a zero change of it), where the source-anchored one returns the source; from noise both
    return the source. The setting is the LoRA's: saved with it, read back by from_pretrained."""
    from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import save_base

    rng = np.random.default_rng(5)
    img = rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8)
    bank = ExemplarBank(rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
                        rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8), ["a", "b"])
    anchored = KontextTiny(KontextTinyConfig(**TINY, anchor_on_init=True))
    planner = KontextTinyPlanner(anchored, text_encoder, exemplars=bank, retrieval_strength=0.3)
    out = planner.edit_batch(img, ["a", "b"], [None, None])
    assert np.abs(out.astype(int) - bank.targets.astype(int)).max() <= 1  # float round trip
    assert np.array_equal(planner.without_retrieval().edit_batch(img, ["a", "b"], [None, None]), img)
    # training: the anchored samples' loss is the change from the retrieved keyframe
    from sweet_pipeline.planner.training import to_model_space
    target, init = to_model_space(img), to_model_space(bank.targets)
    loss = anchored.loss(target, target, target, *text_encoder(["a", "b"]), generator=torch.Generator().manual_seed(0),
                         init=init, init_mask=torch.tensor([True, True]), init_t=torch.tensor([0.1, 0.2]))
    assert torch.isclose(loss, torch.nn.functional.mse_loss(init, target))
    add_lora(anchored)
    save_lora(anchored, tmp_path)
    bank.save(tmp_path, 0.3)
    base_dir = tmp_path / "base"
    base_dir.mkdir()
    save_base(KontextTiny(KontextTinyConfig(**TINY)), base_dir)  # the base editor is source-anchored
    assert KontextTinyPlanner.from_pretrained(base_dir, tmp_path).model.config.anchor_on_init


def test_retrieval_aware_batches_start_from_another_episodes_keyframe(text_encoder):
    from sweet_pipeline.keyframes.triplets import TripletInfo
    from sweet_pipeline.planner.data import MixedSampler, TransitionSampler

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    # episodes 0 and 1 have two transitions each; the nearest *other-episode* same-prompt one is the partner
    prompts, episodes = ["grasp", "lift", "grasp", "lift"], np.array([0, 0, 1, 1])
    bank = ExemplarBank(frames, frames[::-1].copy(), prompts, episodes)
    retrieved = bank.nearest(frames, prompts, exclude_episodes=list(episodes))
    assert np.array_equal(retrieved, frames[::-1][[2, 3, 0, 1]])
    infos = [TripletInfo(int(e), 0, k % 2 + 1, 0, 1, p, "open->closed", "arrow", (0.1, 0.1), (0.5, 0.5))
             for k, (p, e) in enumerate(zip(prompts, episodes))]
    arrays = {"arrow_frames": frames, "source_frames": frames, "target_frames": frames[::-1].copy()}
    sampler = TransitionSampler(arrays, infos, retrieval_fraction=1.0, retrieval_strength=0.3)
    plain = TransitionSampler(arrays, infos)
    batch = MixedSampler([sampler, plain]).sample(np.random.default_rng(0), 4)
    assert batch.init_mask.tolist() == [True, True, False, False]
    assert np.all(batch.init_t[:2] < 0.3) and np.all(batch.init_t[2:] == 0)
    for k in range(2):  # each retrieved start is the target of its source's partner transition
        j = next(j for j in range(4) if np.array_equal(batch.source[k], frames[j]))
        assert np.array_equal(batch.init[k], arrays["target_frames"][[2, 3, 0, 1][j]])
    model = KontextTiny(KontextTinyConfig(**TINY))
    from sweet_pipeline.planner.training import to_model_space
    loss = model.loss(*(to_model_space(x) for x in (batch.target, batch.condition, batch.source)),
                      *text_encoder(batch.prompts), generator=torch.Generator().manual_seed(0),
                      init=to_model_space(batch.init), init_mask=torch.from_numpy(batch.init_mask),
                      init_t=torch.from_numpy(batch.init_t).float())
    assert torch.isfinite(loss)


def test_cue_aware_retrieval_aware_batches_start_from_the_keyframe_that_ends_at_the_cue():
    """With a cue radius the training neighbour is the other-episode exemplar whose gripper ends nearest the
    transition's own cue end, even when another one's source frame is nearer."""
    from sweet_pipeline.keyframes.triplets import TripletInfo
    from sweet_pipeline.planner.data import TransitionSampler

    rng = np.random.default_rng(4)
    frames = rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)
    frames[1] = np.clip(frames[0].astype(int) + 3, 0, 255)  # episode 1's source looks like episode 0's
    ends = [(0.2, 0.2), (0.8, 0.8), (0.21, 0.2)]  # but episode 2's gripper ends where episode 0's cue points
    infos = [TripletInfo(e, 0, 1, 0, 1, "grasp", "open->closed", "arrow", (0.5, 0.5), end)
             for e, end in enumerate(ends)]
    targets = frames[::-1].copy()
    arrays = {"arrow_frames": frames, "source_frames": frames, "target_frames": targets}
    by_frame = TransitionSampler(arrays, infos, retrieval_fraction=1.0).neighbours
    by_cue = TransitionSampler(arrays, infos, retrieval_fraction=1.0, cue_retrieval_radius=0.05).neighbours
    assert np.array_equal(by_frame[0], targets[1]) and np.array_equal(by_cue[0], targets[2])


def test_flow_matching_euler_recovers_the_prediction_and_sdedit_runs_part_of_the_schedule():
    """With a model that always predicts the same x0, Euler integration lands on it, from pure noise or
    from an SDEdit start; SDEdit at strength s runs round(n * s) steps."""
    import torch

    from sweet_pipeline.flow_matching import euler_sample, noised, training_times

    x0 = torch.full((2, 3, 4, 4), 0.25)
    calls = []

    def model(x, t):
        calls.append(float(t[0]))
        return x0

    out = euler_sample(model, torch.randn(2, 3, 4, 4, generator=torch.Generator().manual_seed(0)), 8)
    assert torch.allclose(out, x0, atol=1e-5) and len(calls) == 8 and calls[0] == 1.0
    calls.clear()
    out = euler_sample(model, torch.randn(2, 3, 4, 4), 8, init=torch.zeros(2, 3, 4, 4), strength=0.5)
    assert torch.allclose(out, x0, atol=1e-5) and len(calls) == 4 and abs(calls[0] - 0.5) < 1e-6
    t = training_times(1000, torch.Generator().manual_seed(0))
    assert 0 < float(t.min()) and float(t.max()) < 1 and abs(float(t.mean()) - 0.5) < 0.05
    assert torch.equal(noised(x0, torch.ones_like(x0), torch.zeros(2)), x0)


def test_a_lora_that_trains_the_change_head_saves_it_and_loads_it_back(tmp_path, text_encoder):
    """``lora_trains_change_head`` (a LoRA-time option): add_lora leaves the full-resolution change head
    trainable, save_lora writes it beside the LoRA and from_pretrained puts it back over the base's head; a
    LoRA saved without it keeps the base's head frozen."""
    from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import CHANGE_HEAD_WEIGHTS, save_base

    base_dir = tmp_path / "base"
    base_dir.mkdir()
    save_base(KontextTiny(KontextTinyConfig(**TINY)), base_dir)
    model = KontextTiny(KontextTinyConfig(**TINY, lora_trains_change_head=True))
    model.load_state_dict(KontextTinyPlanner.from_pretrained(base_dir).model.state_dict())
    add_lora(model)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert any(n.startswith("refine.") for n in trainable) and any("lora_" in n for n in trainable)
    with torch.no_grad():
        for p in model.refine.parameters():
            p.add_(0.5)
    lora_dir = tmp_path / "lora"
    lora_dir.mkdir()
    save_lora(model, lora_dir)
    assert (lora_dir / CHANGE_HEAD_WEIGHTS).exists()
    loaded = KontextTinyPlanner.from_pretrained(base_dir, lora_dir).model
    for a, b in zip(loaded.refine.parameters(), model.refine.parameters()):
        assert torch.equal(a, b)
    plain = KontextTiny(KontextTinyConfig(**TINY))
    add_lora(plain)
    assert not any(n.startswith("refine.") for n, p in plain.named_parameters() if p.requires_grad)
    (lora_dir / CHANGE_HEAD_WEIGHTS).unlink()
    with pytest.raises(FileNotFoundError, match="change head"):
        KontextTinyPlanner.from_pretrained(base_dir, lora_dir)


def test_the_kept_window_sits_on_the_retrieved_exemplars_gripper_unless_told_the_cue(text_encoder):
    """The exemplar retrieved for a cue may end several pixels from the cue's end (the bank's ends are where
    demonstrations and counterfactual arms went, not where a user draws), and its gripper is what the window
    keeps: ``on="retrieved"`` puts the window on the exemplar's own end, ``on="cue"`` (the default) on the cue's."""
    rng = np.random.default_rng(4)
    img = rng.integers(0, 255, (1, 32, 32, 3), dtype=np.uint8)
    bank = ExemplarBank(rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
                        rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8), ["a", "a"], episodes=[0, 1],
                        end_points=np.array([[0.25, 0.25], [0.75, 0.75]], np.float32))
    torch.manual_seed(0)
    model = KontextTiny(KontextTinyConfig(**TINY))
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    plain = KontextTinyPlanner(model, text_encoder, exemplars=bank, retrieval_strength=0.5, cue_retrieval_radius=0.1)
    cue = [ArrowCue((0.3, 0.3), (0.6, 0.6), "open->closed")]  # nearest exemplar end: 0.75, 4.8 px away at 32 px
    edit = plain.edit_batch(img, ["a"], cue)
    on_exemplar, on_cue = (plain.with_kept_gripper(8, on).edit_batch(img, ["a"], cue) for on in ("retrieved", "cue"))
    target = bank.targets[1]
    assert np.array_equal(on_exemplar[0, 22:26, 22:26], target[22:26, 22:26])
    assert np.array_equal(on_cue[0, 18:21, 18:21], target[18:21, 18:21])  # the cue's end is at 19.2 px
    assert np.array_equal(on_cue[0, 25:28, 25:28], edit[0, 25:28, 25:28])  # the exemplar's gripper: the edit's
    assert not np.array_equal(edit[0, 22:26, 22:26], target[22:26, 22:26])
    assert plain.with_kept_gripper(8).keep_window_on == "cue"
    with pytest.raises(ValueError, match="keep_window_on"):
        plain.with_kept_gripper(8, "middle")
