import numpy as np
import pytest
import torch

from sweet_pipeline.evaluation.metrics import LpipsScorer, keyframe_metrics, psnr, ssim, to_unit


def test_identical_images_score_perfectly_and_noise_lowers_ssim():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    m = keyframe_metrics(img, img)
    assert m["mse"] == 0 and m["ssim"] == pytest.approx(1.0, abs=1e-6)
    smooth = np.broadcast_to(np.linspace(40, 200, 64)[None, :, None], (2, 64, 64, 3)).astype(np.uint8)
    noisy = np.clip(smooth + rng.normal(0, 25, smooth.shape), 0, 255).astype(np.uint8)
    assert keyframe_metrics(noisy, smooth)["ssim"] < 0.5


def test_psnr_matches_its_definition():
    a = torch.zeros(1, 3, 8, 8)
    b = torch.full((1, 3, 8, 8), 0.1)
    assert float(psnr(a, b)) == pytest.approx(20.0, abs=1e-4)  # 10 log10(1 / 0.01)


def test_ssim_pinned_to_its_closed_form_on_flat_images():
    """Two flat images leave only SSIM's luminance term: (2 mu_a mu_b + C1) / (mu_a^2 + mu_b^2 + C1) with
    C1 = 0.01^2 (the contrast-structure term is C2 / C2 = 1). Pins the library's windowing and constants."""
    a, b = torch.full((1, 3, 32, 32), 0.2), torch.full((1, 3, 32, 32), 0.4)
    c1 = 0.01**2
    assert float(ssim(a, b)) == pytest.approx((2 * 0.2 * 0.4 + c1) / (0.2**2 + 0.4**2 + c1), abs=1e-5)


def test_ssim_is_symmetric_and_sees_structure():
    rng = np.random.default_rng(1)
    a = to_unit(rng.integers(0, 255, (1, 32, 32, 3), dtype=np.uint8))
    b = to_unit(rng.integers(0, 255, (1, 32, 32, 3), dtype=np.uint8))
    assert float(ssim(a, b)) == pytest.approx(float(ssim(b, a)), abs=1e-6)
    assert float(ssim(a, b)) < 0.2


def test_lpips_without_weights_is_unavailable_not_replaced(tmp_path):
    img = np.zeros((1, 64, 64, 3), dtype=np.uint8)
    m = keyframe_metrics(img, img)
    assert m["lpips"] is None and "weights" in m["lpips_unavailable"]
    scorer = LpipsScorer(str(tmp_path / "alexnet.safetensors"))
    assert not scorer.available and "not found" in scorer.reason
    assert keyframe_metrics(img, img, scorer)["lpips"] is None
