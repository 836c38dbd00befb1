"""flux-kontext: FLUX.1-Kontext-dev from a local directory (diffusers FluxKontextPipeline) + peft LoRA."""

from sweet_pipeline.planner.flux_kontext.configuration_flux_kontext import FluxKontextConfig
from sweet_pipeline.planner.flux_kontext.pipeline_flux_kontext import FluxKontextPlanner

__all__ = ["FluxKontextConfig", "FluxKontextPlanner"]
