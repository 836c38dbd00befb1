"""Planner and video-baseline backends, chosen by name (in the manner of LeRobot's ``policies/factory.py``).

Each backend is one folder with its configuration and model, plus a ``backend.py`` whose class
implements ``EditorBackend``; the registry below maps a name to that class's import path, imported
only when asked for, so a CPU user never imports the GPU path. Adding a backend = one folder and one
line in ``PLANNER_BACKENDS`` or ``VIDEO_BACKENDS``.

Every caller (assets, closed loop, ``sweet plan`` / ``sweet rollout``, benchmarks) goes through
``make_backend`` to train and through ``load_planner`` / ``load_video_planner`` to edit; the artifact
directories record which backend wrote them (``backend.json``), so a loader never guesses.
"""

from __future__ import annotations

import importlib
import json
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

PLANNER_BACKENDS: dict[str, str] = {
    "kontext-tiny": "sweet_pipeline.planner.kontext_tiny.backend:KontextTinyBackend",
    "flux-kontext": "sweet_pipeline.planner.flux_kontext.backend:FluxKontextBackend",
}
VIDEO_BACKENDS: dict[str, str] = {
    "wan-tiny": "sweet_pipeline.video_baseline.wan_tiny.backend:WanTinyBackend",
    "wan2.2-ti2v": "sweet_pipeline.video_baseline.wan_ti2v.backend:WanTI2VBackend",
}
REGISTRIES = {"planner": PLANNER_BACKENDS, "video": VIDEO_BACKENDS}
BACKEND_FILE = "backend.json"  # written into every artifact a backend saves: {"backend": name, ...}
DEVICES = ("cpu", "cuda")


@dataclass(frozen=True)
class BackendSettings:
    """What every backend gets from the profile beside its own options."""

    image_size: int  # side the backend edits (or generates) at; frames are resized to it
    inference_steps: int  # denoising steps per edit / clip
    device: str = "cpu"
    clip_frames: int = 0  # video backends: frames per clip, condition frame included
    options: dict[str, Any] = field(default_factory=dict)  # the backend's own config fields, one hop
    # options only the LoRA stage reads (kontext-tiny: anchor_on_init): changing one retrains the LoRA, not the base
    lora_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.device not in DEVICES:
            raise ValueError(f"device {self.device!r}: choose one of {', '.join(DEVICES)}")
        if self.device == "cuda":
            import torch

            if not torch.cuda.is_available():
                raise ValueError("device 'cuda' was asked for, but torch sees no CUDA device on this machine")


class WeightsMissing(FileNotFoundError):
    """A local weight directory that is absent or incomplete (raised before any training starts)."""


class EditorBackend(ABC):
    """What every backend has: its settings, a weight check and the trained module's parameter counts.
    ``PlannerBackend`` and ``VideoBackend`` add the stage operations the assets call; ``load`` (a
    classmethod of each) gives an object with ``edit_batch`` (and ``rollout_batch`` for video)."""

    name: ClassVar[str]
    kind: ClassVar[str]

    def __init__(self, settings: BackendSettings) -> None:
        self.settings = settings
        self.module = None  # the torch module that train_* trained (its trainable parameters were optimised)

    def check_weights(self) -> None:  # noqa: B027 (backends trained here have no weights to check)
        """Raise ``WeightsMissing`` naming the path and the file expected; no-op for backends trained here."""

    def parameter_counts(self) -> tuple[int, int]:
        """(all, trainable) parameters of the module just trained."""
        params = list(self.module.parameters())
        return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)

    def _write_backend_file(self, directory: Path, **extra) -> None:
        (Path(directory) / BACKEND_FILE).write_text(json.dumps({"backend": self.name, **extra}, indent=1))


class PlannerBackend(EditorBackend):
    """Base editor, then LoRA; both resumable from ``checkpoint_dir``."""

    kind = "planner"
    # kontext-tiny trains its base editor here; FLUX's base is the user's local weights
    trains_base: ClassVar[bool] = True
    supports_retrieval: ClassVar[bool] = False

    @abstractmethod
    def train_base(self, sample_batch: Callable, train_config, checkpoint_dir: Path, log=None,
                   on_step: Callable[[int], None] | None = None) -> dict:
        """Train (or, for a pretrained base, only reference) the base editor; the training summary.
        ``on_step(step)`` runs after every optimiser step (the benchmarks score intermediate models)."""

    @abstractmethod
    def save_base(self, directory: Path) -> None: ...

    @abstractmethod
    def train_lora(self, base_dir: Path, sample_batch: Callable, train_config, checkpoint_dir: Path,
                   log=None, on_step: Callable[[int], None] | None = None) -> dict: ...

    @abstractmethod
    def save_lora(self, directory: Path, exemplars=None, retrieval_strength: float = 0.0,
                  cue_retrieval_radius: float = 0.0, keep_gripper_px: float = 0.0,
                  keep_window_on: str = "cue") -> None: ...


class VideoBackend(EditorBackend):
    """One dense-clip model, resumable from ``checkpoint_dir``."""

    kind = "video"

    @abstractmethod
    def train(self, sample_batch: Callable, train_config, checkpoint_dir: Path, log=None,
              on_step: Callable[[int], None] | None = None) -> dict: ...

    @abstractmethod
    def save(self, directory: Path) -> None: ...


def tiny_patch_size(image_size: int) -> int:
    """Pixel-patch side of the CPU backends: 16 at 128 px and up (64 tokens a frame), else 8."""
    return 16 if image_size >= 128 else 8


def _registry(kind: str) -> dict[str, str]:
    if kind not in REGISTRIES:
        raise ValueError(f"backend kind {kind!r}: choose planner or video")
    return REGISTRIES[kind]


def get_backend_class(kind: str, name: str) -> type[EditorBackend]:
    registry = _registry(kind)
    if name not in registry:
        raise ValueError(f"unknown {kind} backend {name!r}; registered: {', '.join(registry)}")
    module, attr = registry[name].split(":")
    return getattr(importlib.import_module(module), attr)


def make_backend(kind: str, name: str, settings: BackendSettings) -> PlannerBackend | VideoBackend:
    """A backend ready to check its weights, train and save (the assets' entry point)."""
    return get_backend_class(kind, name)(settings)


def stored_backend(directory: Path, kind: str) -> dict:
    """The ``backend.json`` of an artifact directory, with a clear error when there is none."""
    path = Path(directory) / BACKEND_FILE
    if not path.exists():
        raise FileNotFoundError(f"{directory}: no {BACKEND_FILE}; not a {kind} artifact written by a registered "
                                f"backend (re-materialise it, or pass the right directory)")
    info = json.loads(path.read_text())
    if "backend" not in info:
        raise ValueError(f"{path}: field 'backend' missing")
    registry = _registry(kind)
    if info["backend"] not in registry:
        raise ValueError(f"{path}: backend {info['backend']!r} is not a registered {kind} backend "
                         f"({', '.join(registry)})")
    return info


def load_planner(base_dir: Path, lora_dir: Path | None = None, *, device: str = "cpu", num_steps: int | None = None,
                 retrieval_strength: float | None = None, cue_retrieval_radius: float | None = None):
    """The planner stored in ``base_dir`` (planner_base) + ``lora_dir`` (planner_lora), by the backend that
    wrote them. ``retrieval_strength`` and ``cue_retrieval_radius`` override the ones stored with the LoRA
    (backends that support retrieval; others refuse a non-zero value)."""
    name = stored_backend(base_dir, "planner")["backend"]
    lora_name = name if lora_dir is None else stored_backend(lora_dir, "planner")["backend"]
    if lora_name != name:
        raise ValueError(f"{lora_dir}: LoRA of backend {lora_name!r} does not fit the {name!r} base in {base_dir}")
    cls = get_backend_class("planner", name)
    extra = {} if cue_retrieval_radius is None else {"cue_retrieval_radius": cue_retrieval_radius}
    return cls.load(Path(base_dir), None if lora_dir is None else Path(lora_dir), device=device, num_steps=num_steps,
                    retrieval_strength=retrieval_strength, **extra)


def load_video_planner(directory: Path, *, device: str = "cpu", num_steps: int | None = None):
    """The video baseline stored in ``directory`` (video_baseline_model), by the backend that wrote it."""
    name = stored_backend(directory, "video")["backend"]
    return get_backend_class("video", name).load(Path(directory), device=device, num_steps=num_steps)


def check_diffusers_directory(model_path: str | Path, what: str) -> Path:
    """A complete diffusers pipeline directory: ``model_index.json`` and, for every component it lists,
    the component's config and weights (or tokenizer files). Raises ``WeightsMissing`` naming the path
    and the file expected. No hub access: offline mode is set for the loaders that follow."""
    import os

    if not model_path:
        raise WeightsMissing(f"{what}: no model_path configured (set it in the profile's backend options to a "
                             "local diffusers directory)")
    path = Path(model_path)
    index = path / "model_index.json"
    if not path.is_dir():
        raise WeightsMissing(f"{path}: {what} directory does not exist (expected {index})")
    if not index.exists():
        raise WeightsMissing(f"{path}: not a diffusers {what} directory: expected {index}")
    try:
        components = json.loads(index.read_text())
    except json.JSONDecodeError as err:
        raise WeightsMissing(f"{index}: not valid JSON ({err})") from err
    for name, entry in components.items():
        if name.startswith("_") or not isinstance(entry, list) or entry[0] is None:
            continue
        library, cls = entry[0], entry[1] or ""
        sub = path / name
        if not sub.is_dir():
            raise WeightsMissing(f"{path}: component {name!r} ({library}.{cls}) expected in {sub}/")
        if "Tokenizer" in cls:
            if not any((sub / f).exists() for f in ("tokenizer.json", "vocab.json", "spiece.model",
                                                     "tokenizer_config.json")):
                raise WeightsMissing(f"{sub}: tokenizer files expected (tokenizer.json or tokenizer_config.json)")
        elif "Scheduler" in cls:
            if not (sub / "scheduler_config.json").exists():
                raise WeightsMissing(f"{sub}: expected {sub / 'scheduler_config.json'}")
        else:
            if not (sub / "config.json").exists():
                raise WeightsMissing(f"{sub}: expected {sub / 'config.json'}")
            _check_weights_present(sub)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    return path


def _check_weights_present(sub: Path) -> None:
    indexes = sorted(sub.glob("*.safetensors.index.json"))
    if indexes:
        shards = set(json.loads(indexes[0].read_text()).get("weight_map", {}).values())
        missing = sorted(s for s in shards if not (sub / s).exists())
        if missing:
            raise WeightsMissing(f"{sub}: shard {sub / missing[0]} listed in {indexes[0].name} is missing "
                                 f"({len(missing)} of {len(shards)} missing)")
        return
    if not list(sub.glob("*.safetensors")):
        raise WeightsMissing(f"{sub}: expected weights {sub}/diffusion_pytorch_model.safetensors or model.safetensors "
                             "(safetensors only; pickled .bin weights are not loaded)")


def weights_fingerprint(model_path: str | Path) -> dict[str, list[int]]:
    """Relative path -> [size, mtime] of every file of a local weight directory: what a base artifact
    records so that new weights in the same place give it a new data version (hashing 30 GB of weights
    on every run would cost minutes)."""
    root = Path(model_path)
    return {str(p.relative_to(root)): [p.stat().st_size, int(p.stat().st_mtime)]
            for p in sorted(root.rglob("*")) if p.is_file()}


def resize_frames(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) or (N, T, H, W, 3) uint8 -> the same at ``size`` x ``size`` (area resampling)."""
    import cv2

    images = np.asarray(images)
    if images.shape[-3:-1] == (size, size):
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    out = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in flat])
    return out.reshape(*images.shape[:-3], size, size, 3)
