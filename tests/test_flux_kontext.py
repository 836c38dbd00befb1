"""The flux-kontext code path on tiny random local components: LoRA training, diffusers-format
save, `load_lora_weights` reload, edits identical before and after reload."""

import numpy as np
import torch
from tiny_components import tiny_flux_kontext_pipeline

from sweet_pipeline.planner.base import ArrowCue
from sweet_pipeline.planner.data import EditBatch
from sweet_pipeline.planner.flux_kontext import FluxKontextConfig, FluxKontextPlanner
from sweet_pipeline.planner.training import TrainConfig


def test_lora_train_save_reload_edit(tmp_path):
    torch.set_num_threads(2)
    cfg = FluxKontextConfig(image_size=32, num_inference_steps=2, max_sequence_length=32, batch_size=2)
    planner = FluxKontextPlanner(tiny_flux_kontext_pipeline(seed=0), cfg)
    planner.add_lora()
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)

    def sample(r, b):
        i = r.integers(0, 2, b)
        return EditBatch(frames[i], frames[i], frames[i + 1], ["lift the red cube step1: move down"] * b)

    before = {n: p.detach().clone() for n, p in planner.pipe.transformer.named_parameters() if p.requires_grad}
    summary = planner.train_steps(sample, TrainConfig(steps=2, batch_size=2, lr=cfg.lr, warmup=1), tmp_path / "ckpt")
    losses = summary["losses"]
    assert len(losses) == 2 and all(np.isfinite(losses))
    changed = [n for n, p in planner.pipe.transformer.named_parameters() if p.requires_grad
               and not torch.equal(before[n], p.detach())]
    assert changed, "LoRA weights did not move"

    cue = ArrowCue((0.2, 0.3), (0.6, 0.7), "open->closed")
    edited = planner.edit_batch(frames[:1], ["lift the red cube step1: move down"], [cue], seed=5)
    path = planner.save_lora(tmp_path)
    assert path.name == cfg.lora_weight_name and path.exists()

    reloaded = FluxKontextPlanner(tiny_flux_kontext_pipeline(seed=0), cfg)
    plain = reloaded.edit_batch(frames[:1], ["lift the red cube step1: move down"], [cue], seed=5)
    reloaded.load_lora(tmp_path)
    again = reloaded.edit_batch(frames[:1], ["lift the red cube step1: move down"], [cue], seed=5)
    assert edited.shape == (1, 32, 32, 3)
    assert np.abs(again.astype(int) - edited.astype(int)).max() <= 1  # same LoRA, same seed
    assert not np.array_equal(plain, edited)  # and the LoRA is what made the difference
