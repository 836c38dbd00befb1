"""The dense video-rollout baseline (the paper's Wan2.2 TI2V comparison): generate the whole clip of a
subtask from the (arrow) frame and the subtask text, and take its last frame as the keyframe.

- ``wan_tiny``: diffusers' WanTransformer3DModel at small size on pixel patches, trained on the CPU
  with the same text encoder, resolution and wall-clock budget as kontext-tiny.
- ``wan_ti2v``: Wan2.2 TI2V 5B from a local directory (diffusers' WanImageToVideoPipeline with
  ``expand_timesteps``) + a peft LoRA, for a GPU.

Both implement the planner interface (``edit_batch``), so ``plan``/``plan_batch`` and the keyframe
metrics treat them exactly like the editing planner.
"""
