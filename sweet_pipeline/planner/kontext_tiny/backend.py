"""kontext-tiny behind the registry: base editor and LoRA trained here (CPU), retrieval-initialised edits."""

from __future__ import annotations

from pathlib import Path

from safetensors.torch import load_file

from sweet_pipeline.backends import BackendSettings, PlannerBackend, tiny_patch_size
from sweet_pipeline.planner.kontext_tiny.configuration_kontext_tiny import KontextTinyConfig
from sweet_pipeline.planner.kontext_tiny.modeling_kontext_tiny import KontextTiny
from sweet_pipeline.planner.kontext_tiny.pipeline_kontext_tiny import (
    KontextTinyPlanner,
    add_lora,
    load_base,
    save_base,
    save_lora,
)
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import train_editor

# KontextTinyConfig fields only the LoRA stage sets (planner_lora_options)
LORA_OPTIONS = ("anchor_on_init", "lora_trains_change_head")


class KontextTinyBackend(PlannerBackend):
    name = "kontext-tiny"
    trains_base = True
    supports_retrieval = True

    def __init__(self, settings: BackendSettings) -> None:
        super().__init__(settings)
        if settings.device != "cpu":
            raise ValueError("kontext-tiny is the CPU backend (device 'cpu'); on a GPU use flux-kontext")
        size = settings.image_size
        options = dict(settings.options)
        # latent mode: a pretrained autoencoder's safetensors (benchmarks.planner_latent trains one)
        self.autoencoder_weights = options.pop("autoencoder_weights", None)
        if self.autoencoder_weights and not options.get("latent_channels"):
            raise ValueError("kontext-tiny option autoencoder_weights needs latent_channels > 0 (latent mode)")
        # options override any field
        self.model_config = KontextTinyConfig(**{"image_size": size, "patch_size": tiny_patch_size(size),
                                                 "num_inference_steps": settings.inference_steps, **options})
        unknown = sorted(set(settings.lora_options) - set(LORA_OPTIONS))
        if unknown:
            raise ValueError(f"kontext-tiny LoRA options {unknown} (planner_lora_options): it knows "
                             f"{', '.join(LORA_OPTIONS)}")
        # LoRA-time settings, stored with the LoRA; read from ``options`` too (profiles written before them)
        self.lora_settings = {k: bool(settings.lora_options.get(k, getattr(self.model_config, k)))
                              for k in LORA_OPTIONS}

    def train_base(self, sample_batch, train_config, checkpoint_dir: Path, log=None, on_step=None) -> dict:
        self.module = KontextTiny(self.model_config)
        if self.autoencoder_weights:
            self.module.autoencoder.load_state_dict(load_file(self.autoencoder_weights))
        return self._train(sample_batch, train_config, checkpoint_dir, log, on_step)

    def save_base(self, directory: Path) -> None:
        save_base(self.module, directory)
        self._write_backend_file(directory)

    def train_lora(self, base_dir: Path, sample_batch, train_config, checkpoint_dir: Path, log=None,
                   on_step=None) -> dict:
        self.module = load_base(base_dir)
        for name, value in self.lora_settings.items():
            setattr(self.module.config, name, value)
        add_lora(self.module)
        return self._train(sample_batch, train_config, checkpoint_dir, log, on_step)

    def save_lora(self, directory: Path, exemplars=None, retrieval_strength: float = 0.0,
                  cue_retrieval_radius: float = 0.0, keep_gripper_px: float = 0.0,
                  keep_window_on: str = "cue") -> None:
        save_lora(self.module, directory)
        if exemplars is not None:
            exemplars.save(directory, retrieval_strength, cue_retrieval_radius, keep_gripper_px, keep_window_on)
        self._write_backend_file(directory)

    def _train(self, sample_batch, train_config, checkpoint_dir: Path, log, on_step) -> dict:
        text = MiniLMTextEncoder(max_tokens=self.module.config.text_tokens)
        return train_editor(self.module, sample_batch, text, train_config, checkpoint_dir, log=log, on_step=on_step)

    @classmethod
    def load(cls, base_dir: Path, lora_dir: Path | None, *, device: str = "cpu", num_steps: int | None = None,
             retrieval_strength: float | None = None, cue_retrieval_radius: float | None = None) -> KontextTinyPlanner:
        if device != "cpu":
            raise ValueError("kontext-tiny runs on the CPU (device 'cpu')")
        return KontextTinyPlanner.from_pretrained(base_dir, lora_dir, num_steps=num_steps,
                                                  retrieval_strength=retrieval_strength,
                                                  cue_retrieval_radius=cue_retrieval_radius)
