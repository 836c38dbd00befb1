"""Keyframe metrics on [0, 1] images: MSE, PSNR, SSIM, and LPIPS when its backbone weights exist.

PSNR and SSIM are torchmetrics' (maintained, and the definitions the paper's numbers use): SSIM as
Wang et al. (2004), 11x11 Gaussian window (sigma 1.5), K1=0.01, K2=0.03, data range 1, per channel
and averaged over the valid windows; PSNR per image with data range 1. LPIPS uses the `lpips`
package with backbone weights from a path the user gives; without them LPIPS is reported as
unavailable (None plus the reason), never replaced by a different network.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


def to_unit(images: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float in [0, 1]."""
    arr = np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    return torch.from_numpy(arr).permute(0, 3, 1, 2).float() / 255.0


def mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return ((a - b) ** 2).flatten(1).mean(1)


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-image PSNR (dB) of (N, C, H, W) tensors in [0, 1]."""
    from torchmetrics.functional.image import peak_signal_noise_ratio

    return peak_signal_noise_ratio(a, b, data_range=1.0, reduction="none", dim=(1, 2, 3))


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-image SSIM of (N, C, H, W) tensors in [0, 1]."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    return structural_similarity_index_measure(a, b, gaussian_kernel=True, sigma=1.5, kernel_size=11,
                                               data_range=1.0, k1=0.01, k2=0.03, reduction="none")


@dataclass
class LpipsScorer:
    """LPIPS with backbone weights loaded from ``weights_path`` (a torchvision AlexNet/VGG state dict
    in safetensors or the lpips package's .pth), or unavailable with a reason."""

    weights_path: str | None = None
    net: str = "alex"

    def __post_init__(self) -> None:
        self.model = None
        self.reason = None
        if not self.weights_path:
            self.reason = "no LPIPS backbone weights given (set lpips_weights to an AlexNet/VGG state dict)"
            return
        path = Path(self.weights_path)
        if not path.exists():
            self.reason = f"LPIPS backbone weights not found at {path}"
            return
        try:
            import lpips
        except ImportError:
            self.reason = "the lpips package is not installed"
            return
        model = lpips.LPIPS(net=self.net, pretrained=True, pnet_rand=True, verbose=False)
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)  # tensors only, no pickle code
        missing = model.net.load_state_dict(_backbone_state(state, model.net), strict=False)
        if missing.missing_keys:
            self.reason = (f"LPIPS weights at {path} do not fit the {self.net} backbone: "
                           f"missing {missing.missing_keys[:3]}")
            return
        self.model = model.eval()

    @property
    def available(self) -> bool:
        return self.model is not None

    def __call__(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor | None:
        if self.model is None:
            return None
        with torch.no_grad():
            return self.model(a * 2 - 1, b * 2 - 1).flatten()


def _backbone_state(state: dict, net: torch.nn.Module) -> dict:
    """Map a torchvision ``features.N`` state dict onto lpips' sliced backbone (sliceK.N)."""
    wanted = net.state_dict().keys()
    if set(state) >= set(wanted):
        return {k: state[k] for k in wanted}
    out = {}
    for key in wanted:  # e.g. slice1.0.weight -> features.0.weight
        _, idx, param = key.split(".", 2)
        src = f"features.{idx}.{param}"
        if src in state:
            out[key] = state[src]
    return out


def keyframe_metrics(pred: np.ndarray, target: np.ndarray, lpips_scorer: LpipsScorer | None = None) -> dict:
    """Mean metrics over N image pairs (uint8 (N, H, W, 3))."""
    a, b = to_unit(pred), to_unit(target)
    out = {
        "mse": float(mse(a, b).mean()),
        "psnr": float(psnr(a, b).mean()),
        "ssim": float(ssim(a, b).mean()),
        "lpips": None,
        "lpips_unavailable": None,
        "n": int(a.shape[0]),
    }
    scorer = lpips_scorer or LpipsScorer(None)
    if scorer.available:
        out["lpips"] = float(scorer(a, b).mean())
    else:
        out["lpips_unavailable"] = scorer.reason
    return out
