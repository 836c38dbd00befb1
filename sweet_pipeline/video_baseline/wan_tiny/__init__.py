"""wan-tiny: Wan2.2 TI2V's design (first frame clean and fixed, per-token timesteps) at small size."""

from sweet_pipeline.video_baseline.wan_tiny.configuration_wan_tiny import WanTinyConfig
from sweet_pipeline.video_baseline.wan_tiny.modeling_wan_tiny import WanTiny
from sweet_pipeline.video_baseline.wan_tiny.pipeline_wan_tiny import WanTinyPlanner, load_wan_tiny, save_wan_tiny

__all__ = ["WanTiny", "WanTinyConfig", "WanTinyPlanner", "load_wan_tiny", "save_wan_tiny"]
