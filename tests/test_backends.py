"""Backends by name: every registered planner and video backend trains two steps, saves, loads back
through the registry and gives identical edits, plans and rollouts after reload. GPU backends run here
on tiny random local components (the layout of a user's downloaded weights), on the CPU."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tiny_components import save_tiny_flux_kontext, save_tiny_wan_ti2v

from sweet_pipeline.backends import (
    PLANNER_BACKENDS,
    VIDEO_BACKENDS,
    BackendSettings,
    WeightsMissing,
    load_planner,
    load_video_planner,
    make_backend,
)
from sweet_pipeline.planner.base import ArrowCue, PlanStep, plan
from sweet_pipeline.planner.data import EditBatch
from sweet_pipeline.planner.training import TrainConfig

SIZE = 32
PROMPT = "lift the red cube step1: move down"
CUE = ArrowCue((0.2, 0.3), (0.6, 0.7), "open->closed")
# small models of every backend; the GPU backends' model_path is filled in by the fixture
PLANNER_OPTIONS = {
    "kontext-tiny": dict(num_layers=1, num_single_layers=1, num_attention_heads=2, attention_head_dim=16,
                         axes_dims_rope=(4, 6, 6), text_tokens=8),
    "flux-kontext": dict(dtype="float32", max_sequence_length=32),
}
VIDEO_OPTIONS = {
    "wan-tiny": dict(num_layers=1, num_attention_heads=2, attention_head_dim=12, ffn_dim=32, text_tokens=8),
    "wan2.2-ti2v": dict(dtype="float32", max_sequence_length=16, guidance_scale=1.0),
}
CLIP_FRAMES = {"wan-tiny": 3, "wan2.2-ti2v": 5}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    return {"flux-kontext": str(save_tiny_flux_kontext(root / "flux")),
            "wan2.2-ti2v": str(save_tiny_wan_ti2v(root / "wan"))}


def _options(table: dict, name: str, weights: dict) -> dict:
    return {**table[name], **({"model_path": weights[name]} if name in weights else {})}


def _frames(n: int = 4) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (n, SIZE, SIZE, 3), dtype=np.uint8)


def test_every_backend_has_a_test():
    assert set(PLANNER_OPTIONS) == set(PLANNER_BACKENDS) and set(VIDEO_OPTIONS) == set(VIDEO_BACKENDS)


@pytest.mark.parametrize("name", list(PLANNER_BACKENDS))
def test_planner_backend_trains_saves_loads_and_plans(name, weights, tmp_path):
    torch.set_num_threads(2)
    frames = _frames()

    def sample(rng, b):
        i = rng.integers(0, 2, b)
        return EditBatch(frames[i], frames[i], frames[i + 1], [PROMPT] * b)

    settings = BackendSettings(image_size=SIZE, inference_steps=2, options=_options(PLANNER_OPTIONS, name, weights))
    backend = make_backend("planner", name, settings)
    backend.check_weights()
    cfg = TrainConfig(steps=2, batch_size=2, lr=1e-3, checkpoint_every=1)
    base, lora = tmp_path / "base", tmp_path / "lora"
    base.mkdir(), lora.mkdir()
    backend.train_base(sample, cfg, tmp_path / "ckpt-base")
    backend.save_base(base)
    summary = backend.train_lora(base, sample, cfg, tmp_path / "ckpt-lora")
    assert summary["steps_done"] == 2 and all(np.isfinite(summary["losses"]))
    backend.save_lora(lora)
    assert json.loads((lora / "backend.json").read_text())["backend"] == name

    planner = load_planner(base, lora)
    assert planner.name == name and planner.image_size == SIZE
    edits = planner.edit_batch(frames[:2], [PROMPT] * 2, [CUE, None], seed=3)
    keyframes = plan(planner, frames[0], [PlanStep(PROMPT, CUE), PlanStep(PROMPT)], seed=3)
    assert edits.shape == (2, SIZE, SIZE, 3) and edits.dtype == np.uint8 and len(keyframes) == 3
    again = load_planner(base, lora)
    assert np.array_equal(again.edit_batch(frames[:2], [PROMPT] * 2, [CUE, None], seed=3), edits)
    assert all(np.array_equal(a, b) for a, b in zip(plan(again, frames[0], [PlanStep(PROMPT, CUE), PlanStep(PROMPT)],
                                                        seed=3), keyframes))


@pytest.mark.parametrize("name", list(VIDEO_BACKENDS))
def test_video_backend_trains_saves_loads_and_rolls_out(name, weights, tmp_path):
    torch.set_num_threads(2)
    frames = _frames(8)
    n = CLIP_FRAMES[name] - 1

    def sample(rng, b):
        i = rng.integers(0, 2, b)
        return EditBatch(frames[i], frames[i], np.stack([frames[j + 1:j + 1 + n] for j in i]), [PROMPT] * b)

    settings = BackendSettings(image_size=SIZE, inference_steps=2, clip_frames=CLIP_FRAMES[name],
                               options=_options(VIDEO_OPTIONS, name, weights))
    backend = make_backend("video", name, settings)
    summary = backend.train(sample, TrainConfig(steps=2, batch_size=2, lr=1e-3, checkpoint_every=1),
                            tmp_path / "ckpt")
    assert summary["steps_done"] == 2 and all(np.isfinite(summary["losses"]))
    out = tmp_path / "model"
    out.mkdir()
    backend.save(out)
    video = load_video_planner(out)
    clip = video.rollout_batch(frames[:1], [PROMPT], [CUE], seed=5)
    assert clip.shape == (1, n, SIZE, SIZE, 3)
    assert np.array_equal(video.edit_batch(frames[:1], [PROMPT], [CUE], seed=5)[0], clip[0, -1])
    assert np.array_equal(load_video_planner(out).rollout_batch(frames[:1], [PROMPT], [CUE], seed=5), clip)


def test_unknown_backend_and_device_are_named():
    with pytest.raises(ValueError, match="unknown planner backend 'flux'.*kontext-tiny, flux-kontext"):
        make_backend("planner", "flux", BackendSettings(image_size=SIZE, inference_steps=2))
    with pytest.raises(ValueError, match="device 'tpu'"):
        BackendSettings(image_size=SIZE, inference_steps=2, device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            BackendSettings(image_size=SIZE, inference_steps=2, device="cuda")


def test_missing_or_incomplete_weights_name_the_path_and_file(weights, tmp_path):
    import shutil

    def check(path):
        make_backend("planner", "flux-kontext", BackendSettings(
            image_size=SIZE, inference_steps=2, options={"model_path": str(path)})).check_weights()

    with pytest.raises(WeightsMissing, match="no model_path configured"):
        check("")
    with pytest.raises(WeightsMissing, match=f"{tmp_path / 'absent'}: FLUX.1-Kontext-dev directory does not exist"):
        check(tmp_path / "absent")
    broken = tmp_path / "flux"
    shutil.copytree(weights["flux-kontext"], broken)
    weights_file = next((broken / "transformer").glob("*.safetensors"))
    weights_file.unlink()
    with pytest.raises(WeightsMissing, match=r"transformer: expected weights .*diffusion_pytorch_model.safetensors"):
        check(broken)
    (broken / "vae" / "config.json").unlink()
    (broken / "model_index.json").unlink()
    with pytest.raises(WeightsMissing, match=r"expected .*model_index.json"):
        check(broken)


def test_cpu_user_never_imports_the_gpu_path():
    code = ("import sys; from sweet_pipeline.backends import make_backend, BackendSettings; "
            "make_backend('planner', 'kontext-tiny', BackendSettings(image_size=32, inference_steps=2)); "
            "make_backend('video', 'wan-tiny', BackendSettings(image_size=32, inference_steps=2, clip_frames=3)); "
            "print(sorted(m for m in sys.modules if 'flux_kontext' in m or 'wan_ti2v' in m))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_gpu_check_runs_at_toy_sizes_on_the_cpu(tmp_path, capsys):
    """The GPU check's code path (full-size configs swapped for toy ones): every figure is measured."""
    from benchmarks.gpu_check import main

    out = tmp_path / "gpu.json"
    result = main(["--tiny", "--device", "cpu", "--image-size", "64", "--video-size", "64", "--frames", "5",
                   "--steps", "2", "--train-steps", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == result
    for key in ("flux_lora_seconds_per_step", "flux_seconds_per_edit", "wan_seconds_per_clip",
                "video_to_plan_latency_ratio"):
        assert result[key] > 0, key
    assert result["flux_lora_parameters"] > 0 and result["flux_lora_peak_gb"] is None  # no GPU memory on the CPU
    assert capsys.readouterr().out.count("gpu_check cpu (tiny)") == 1
