"""flux-kontext behind the registry: FLUX.1-Kontext-dev from a local directory is the base (nothing is
trained for it here; the base artifact records where the weights are and their fingerprint), the
planner LoRA is trained with the editor's resumable loop."""

from __future__ import annotations

import json
from pathlib import Path

from sweet_pipeline.backends import BACKEND_FILE, BackendSettings, PlannerBackend
from sweet_pipeline.planner.diffusers_lora import LocalDiffusersLora
from sweet_pipeline.planner.flux_kontext.configuration_flux_kontext import FluxKontextConfig
from sweet_pipeline.planner.flux_kontext.pipeline_flux_kontext import FluxKontextPlanner, load_pipeline


class FluxKontextBackend(LocalDiffusersLora, PlannerBackend):
    name = "flux-kontext"
    trains_base = False
    weights_name = "FLUX.1-Kontext-dev"
    config_class = FluxKontextConfig
    planner_class = FluxKontextPlanner
    pipeline_loader = staticmethod(load_pipeline)

    def __init__(self, settings: BackendSettings) -> None:
        super().__init__(settings)
        if settings.lora_options:
            raise ValueError(f"flux-kontext has no LoRA-only options (planner_lora_options): got "
                             f"{sorted(settings.lora_options)}; its LoRA settings (lora_rank ...) are planner_options")
        self.config = FluxKontextConfig(**{"image_size": settings.image_size,
                                           "num_inference_steps": settings.inference_steps, **settings.options})
        self.planner: FluxKontextPlanner | None = None

    def train_base(self, sample_batch, train_config, checkpoint_dir: Path, log=None, on_step=None) -> dict:
        if log:
            log(f"flux-kontext: the base editor is {self.weights_name} at {self.config.model_path} (not trained here)")
        return {"losses": [], "seconds": 0.0, "total_seconds": 0.0, "resumed_from": 0, "steps_done": 0}

    def save_base(self, directory: Path) -> None:
        self._write_backend_file(directory, **self._weights_reference())

    def train_lora(self, base_dir: Path, sample_batch, train_config, checkpoint_dir: Path, log=None,
                   on_step=None) -> dict:
        return self._train_lora(sample_batch, train_config, checkpoint_dir, log, on_step)

    def save_lora(self, directory: Path, exemplars=None, retrieval_strength: float = 0.0,
                  cue_retrieval_radius: float = 0.0, keep_gripper_px: float = 0.0,
                  keep_window_on: str = "cue") -> None:
        if retrieval_strength:
            raise ValueError("flux-kontext samples every edit from noise; set planner_retrieval_strength = 0")
        self.planner.save_lora(directory)
        self._write_backend_file(directory, lora_weight_name=self.config.lora_weight_name)

    @classmethod
    def load(cls, base_dir: Path, lora_dir: Path | None, *, device: str = "cpu", num_steps: int | None = None,
             retrieval_strength: float | None = None, cue_retrieval_radius: float | None = None) -> FluxKontextPlanner:
        if retrieval_strength or cue_retrieval_radius:
            raise ValueError("flux-kontext has no retrieval-initialised editing (retrieval_strength and "
                             "cue_retrieval_radius must be 0)")
        planner = cls._from_reference(json.loads((Path(base_dir) / BACKEND_FILE).read_text()), device, num_steps)
        if lora_dir is not None:
            planner.load_lora(lora_dir)
        return planner
