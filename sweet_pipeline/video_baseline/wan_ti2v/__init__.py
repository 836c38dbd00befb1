"""wan2.2-ti2v: Wan2.2 TI2V 5B from a local directory (diffusers WanImageToVideoPipeline) + peft LoRA."""

from sweet_pipeline.video_baseline.wan_ti2v.configuration_wan_ti2v import WanTI2VConfig
from sweet_pipeline.video_baseline.wan_ti2v.pipeline_wan_ti2v import WanTI2VPlanner

__all__ = ["WanTI2VConfig", "WanTI2VPlanner"]
