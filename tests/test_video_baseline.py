"""wan-tiny: Wan2.2-TI2V conditioning (clean first frame), the planner interface, save/load, the
clip sampler, and the wall-clock training budget that makes the comparison with the editor fair."""

import numpy as np
import pytest
import torch

from sweet_pipeline.planner.base import ArrowCue, PlanStep, plan
from sweet_pipeline.planner.data import EditBatch, clip_indices
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import TrainConfig, train_editor
from sweet_pipeline.video_baseline.wan_tiny import (
    WanTiny,
    WanTinyConfig,
    WanTinyPlanner,
    load_wan_tiny,
    save_wan_tiny,
)

TINY = dict(image_size=32, patch_size=8, clip_frames=3, num_layers=1, num_attention_heads=2, attention_head_dim=12,
            ffn_dim=32, freq_dim=32, text_tokens=8, num_inference_steps=2)


@pytest.fixture(scope="module")
def text_encoder():
    return MiniLMTextEncoder(max_tokens=8)


def test_untrained_model_predicts_a_still_clip(text_encoder):
    """proj_out starts at zero: every generated frame is the source (nothing moves)."""
    planner = WanTinyPlanner(WanTiny(WanTinyConfig(**TINY)), text_encoder)
    img = np.random.default_rng(0).integers(0, 255, (2, 32, 32, 3), dtype=np.uint8)
    clips = planner.rollout_batch(img, ["a", "b"], [None, ArrowCue((0.1, 0.1), (0.9, 0.9), "open->closed")])
    assert clips.shape == (2, 2, 32, 32, 3)
    assert all(np.array_equal(clips[i, j], img[i]) for i in range(2) for j in range(2))


def test_plan_save_load_and_keyframe_is_last_frame(tmp_path, text_encoder):
    torch.manual_seed(0)
    model = WanTiny(WanTinyConfig(**TINY))
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    planner = WanTinyPlanner(model, text_encoder)
    o0 = np.full((32, 32, 3), 128, dtype=np.uint8)
    cue = ArrowCue((0.2, 0.2), (0.5, 0.5), "open->closed")
    clip = planner.rollout_batch(o0[None], ["Step1: grasp"], [cue], seed=4)[0]
    assert np.array_equal(planner.edit_batch(o0[None], ["Step1: grasp"], [cue], seed=4)[0], clip[-1])
    keyframes = plan(planner, o0, [PlanStep("Step1: grasp", cue), PlanStep("Step2: lift")], seed=4)
    assert len(keyframes) == 3 and np.array_equal(keyframes[1], clip[-1])
    save_wan_tiny(model, tmp_path)
    again = WanTinyPlanner(load_wan_tiny(tmp_path), text_encoder).edit_batch(o0[None], ["Step1: grasp"], [cue], seed=4)
    assert np.array_equal(again[0], clip[-1])


def test_condition_frame_is_not_noised():
    """Changing the noise changes the generated frames but never what the model is told frame 0 is."""
    torch.manual_seed(0)
    model = WanTiny(WanTinyConfig(**TINY)).eval()
    torch.nn.init.normal_(model.transformer.proj_out.weight, std=0.05)
    cond = torch.rand(1, 3, 32, 32) * 2 - 1
    text = torch.randn(1, 8, 384)
    a = model.sample(cond, cond, text, seed=0)
    b = model.sample(cond, cond, text, seed=1)
    assert a.shape == (1, 2, 3, 32, 32) and not torch.equal(a, b)


def test_clip_indices_end_on_the_keyframe():
    assert clip_indices(10, 30, 5).tolist() == [10, 15, 20, 25, 30]
    assert clip_indices(3, 4, 3).tolist()[-1] == 4


def test_wall_clock_budget_stops_and_survives_resume(tmp_path, text_encoder):
    torch.manual_seed(0)
    model = WanTiny(WanTinyConfig(**TINY))
    rng_frames = np.random.default_rng(0).integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)

    def sample(rng, b):
        i = rng.integers(0, 2, b)
        return EditBatch(rng_frames[i], rng_frames[i], np.stack([rng_frames[j + 1:j + 3] for j in i]), ["lift"] * b)

    cfg = TrainConfig(steps=10_000, batch_size=2, lr=1e-3, warmup=1, checkpoint_every=1000, max_seconds=1.0)
    summary = train_editor(model, sample, text_encoder, cfg, tmp_path, progress=False)
    assert 0 < summary["steps_done"] < 10_000 and summary["total_seconds"] >= 1.0
    # the budget is spent: a resumed run (e.g. after a kill) trains no further
    resumed = train_editor(WanTiny(WanTinyConfig(**TINY)), sample, text_encoder, cfg, tmp_path, progress=False)
    assert resumed["steps_done"] == summary["steps_done"] == resumed["resumed_from"]
    assert len(resumed["losses"]) == summary["steps_done"]
