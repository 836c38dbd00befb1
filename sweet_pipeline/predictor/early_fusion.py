"""Early fusion of the current frame and the goal keyframe: lerobot's Diffusion Policy with one image
encoder over their 6-channel stack instead of one ResNet each (``PredictorSettings.goal_fusion = "early"``).

Why: the two ResNets are most of a CPU training step, and encoded apart the goal reaches the policy only
as spatial-softmax keypoints, so a grasp point a few pixels away from the gripper must survive two
separate pools before the U-Net can compare them. Stacked on channels, the first convolution sees where
frame and goal differ, and the step costs one encoder. The fused encoder keeps both encoders' budget:
twice the keypoints and twice the feature width, so the U-Net's conditioning has the same size. Any other
camera (the eye-in-hand one) keeps an encoder of its own.
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionRgbEncoder, SpatialSoftmax
from lerobot.policies.utils import get_output_shape
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE
from torch import Tensor, nn

from sweet_pipeline.predictor.configuration_goal_diffusion import CURRENT_IMAGE, GOAL_IMAGE


def fuse_pair_encoder(encoder: DiffusionRgbEncoder, side: tuple[int, int]) -> DiffusionRgbEncoder:
    """``encoder`` (lerobot's, for one RGB image) made to read two stacked on channels: a 6-channel
    first convolution, twice the keypoints and twice the output width. ``side``: the (H, W) the
    backbone sees (after lerobot's resize and crop)."""
    conv1 = encoder.backbone[0]
    if not isinstance(conv1, nn.Conv2d) or conv1.in_channels != 3:
        raise ValueError(f"expected a ResNet whose first module is a 3-channel Conv2d, got {conv1!r}")
    encoder.backbone[0] = nn.Conv2d(6, conv1.out_channels, conv1.kernel_size, conv1.stride, conv1.padding,
                                    bias=conv1.bias is not None)
    num_kp = 2 * encoder.pool._out_c
    feature_map = get_output_shape(encoder.backbone, (1, 6, *side))[1:]
    encoder.pool = SpatialSoftmax(feature_map, num_kp=num_kp)
    encoder.feature_dim = 2 * num_kp
    encoder.out = nn.Linear(2 * num_kp, encoder.feature_dim)
    return encoder


class EarlyFusionDiffusionModel(DiffusionModel):
    """lerobot's ``DiffusionModel`` whose ``rgb_encoder[0]`` reads the current frame and the goal keyframe
    stacked on channels; ``rgb_encoder[1:]`` are any further cameras' own encoders, in
    ``config.image_features`` order."""

    def __init__(self, config: DiffusionConfig, side: tuple[int, int]) -> None:
        super().__init__(config)
        names = list(config.image_features)
        if names[:2] != [CURRENT_IMAGE, GOAL_IMAGE] or not config.use_separate_rgb_encoder_per_camera:
            raise ValueError(f"early goal fusion needs {CURRENT_IMAGE} then {GOAL_IMAGE} first and one encoder per "
                             f"camera, got image features {names}")
        encoders = list(self.rgb_encoder)
        # the U-Net was sized for one feature vector per image; the fused one is two wide, so it still fits
        self.rgb_encoder = nn.ModuleList([fuse_pair_encoder(encoders[0], side), *encoders[2:]])

    def _prepare_global_conditioning(self, batch: dict[str, Tensor]) -> Tensor:
        batch_size, n_obs_steps = batch[OBS_STATE].shape[:2]
        images = batch[OBS_IMAGES].flatten(0, 1)  # (B * n_obs, n_images, C, H, W)
        views = [torch.cat([images[:, 0], images[:, 1]], dim=1), *images[:, 2:].unbind(1)]
        features = torch.cat([encoder(view) for encoder, view in zip(self.rgb_encoder, views, strict=True)], dim=-1)
        # state first, then the image features, per observation step: lerobot's own layout
        cond = torch.cat([batch[OBS_STATE], features.unflatten(0, (batch_size, n_obs_steps))], dim=-1)
        return cond.flatten(start_dim=1)
