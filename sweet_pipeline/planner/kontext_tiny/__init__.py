"""kontext-tiny: FLUX.1-Kontext's in-context editing design at small size, trained on the CPU."""

from sweet_pipeline.planner.kontext_tiny.configuration_kontext_tiny import KontextTinyConfig
from sweet_pipeline.planner.kontext_tiny.modeling_kontext_tiny import KontextTiny

__all__ = ["KontextTiny", "KontextTinyConfig"]
