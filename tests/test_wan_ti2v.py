"""The wan2.2-ti2v code path on tiny random local components: LoRA training on clips, diffusers-format
save, `load_lora_weights` reload, rollouts identical before and after reload."""

import numpy as np
import torch
from tiny_components import tiny_wan_ti2v_pipeline

from sweet_pipeline.planner.base import ArrowCue
from sweet_pipeline.planner.data import EditBatch
from sweet_pipeline.planner.training import TrainConfig
from sweet_pipeline.video_baseline.wan_ti2v import WanTI2VConfig, WanTI2VPlanner

PROMPT = "lift the red cube step1: move down"


def test_wan_lora_train_save_reload_rollout(tmp_path):
    torch.set_num_threads(2)
    cfg = WanTI2VConfig(image_size=32, num_frames=5, num_inference_steps=2, max_sequence_length=16, batch_size=2,
                        guidance_scale=1.0)
    planner = WanTI2VPlanner(tiny_wan_ti2v_pipeline(seed=0), cfg)
    planner.add_lora()
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)

    def sample(r, b):
        i = r.integers(0, 2, b)
        return EditBatch(frames[i], frames[i], np.stack([frames[j + 1:j + 5] for j in i]), [PROMPT] * b)

    before = {n: p.detach().clone() for n, p in planner.pipe.transformer.named_parameters() if p.requires_grad}
    summary = planner.train_steps(sample, TrainConfig(steps=2, batch_size=2, lr=cfg.lr, warmup=1), tmp_path / "ckpt")
    losses = summary["losses"]
    assert len(losses) == 2 and all(np.isfinite(losses))
    assert any(not torch.equal(before[n], p.detach()) for n, p in planner.pipe.transformer.named_parameters()
               if p.requires_grad), "LoRA weights did not move"

    cue = ArrowCue((0.2, 0.3), (0.6, 0.7), "open->closed")
    clip = planner.rollout_batch(frames[:1], [PROMPT], [cue], seed=5)
    assert clip.shape == (1, 4, 32, 32, 3)
    keyframe = planner.edit_batch(frames[:1], [PROMPT], [cue], seed=5)
    assert np.array_equal(keyframe[0], clip[0, -1])  # the keyframe is the clip's last frame
    path = planner.save_lora(tmp_path)
    assert path.name == cfg.lora_weight_name and path.exists()

    reloaded = WanTI2VPlanner(tiny_wan_ti2v_pipeline(seed=0), cfg)
    plain = reloaded.edit_batch(frames[:1], [PROMPT], [cue], seed=5)
    reloaded.load_lora(tmp_path)
    again = reloaded.edit_batch(frames[:1], [PROMPT], [cue], seed=5)
    assert np.abs(again.astype(int) - keyframe.astype(int)).max() <= 1  # same LoRA, same seed
    assert not np.array_equal(plain, keyframe)  # and the LoRA is what made the difference
