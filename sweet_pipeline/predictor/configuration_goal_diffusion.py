"""Configuration of the goal-conditioned action predictor: LeRobot's DiffusionConfig with the goal
keyframe as a second image feature encoded by its own ResNet (``use_separate_rgb_encoder_per_camera``),
so the current frame and the goal are encoded independently and concatenated, as in the paper."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from sweet_pipeline.data.schema import ACTION_DIM, STATE_NAMES

CURRENT_IMAGE = "observation.images.agentview"
GOAL_IMAGE = "observation.images.goal"
STATE = "observation.state"
ACTION = "action"
VARIANTS = ("real", "gen", "mix")  # which goal keyframes the predictor trains on


@dataclass
class PredictorSettings:
    """The sizes that decide cost on a CPU; everything else is lerobot's Diffusion Policy default."""

    image_size: int = 84  # frames are resized to this (INTER_AREA) before the encoders
    crop_ratio: float = 0.9  # random crop at training, centre crop at inference
    # Goal keyframes low-passed to this side (area-downsampled, then bilinear back to image_size);
    # 0 = full detail. A small planner's edits are speckled ghosts of the arm: coarse, they keep where
    # the arm and object are and look like real keyframes, so one goal encoder can read both.
    goal_resolution: int = 0
    vision_backbone: str = "resnet18"
    spatial_softmax_num_keypoints: int = 32
    down_dims: tuple[int, ...] = (64, 128, 256)
    diffusion_step_embed_dim: int = 64
    n_obs_steps: int = 1
    horizon: int = 16
    n_action_steps: int = 8
    num_train_timesteps: int = 100  # DDPM, squared-cosine schedule (paper)
    inference_sampler: str = "ddim"  # "ddpm" (all 100 steps) or "ddim"
    num_inference_steps: int = 10
    extra: dict = field(default_factory=dict)  # any other DiffusionConfig field, passed through

    def to_json(self) -> dict:
        return asdict(self)


def make_diffusion_config(settings: PredictorSettings, device: str = "cpu"):
    """A lerobot ``DiffusionConfig`` for current frame + goal keyframe + proprioception -> actions."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    s = settings
    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, s.image_size, s.image_size))
    crop = int(s.image_size * s.crop_ratio)
    return DiffusionConfig(
        input_features={CURRENT_IMAGE: image, GOAL_IMAGE: image,
                        STATE: PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_NAMES),))},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        n_obs_steps=s.n_obs_steps,
        horizon=s.horizon,
        n_action_steps=s.n_action_steps,
        drop_n_last_frames=max(0, s.horizon - s.n_action_steps - s.n_obs_steps + 1),
        vision_backbone=s.vision_backbone,
        pretrained_backbone_weights=None,  # nothing can be downloaded; trained from scratch
        use_group_norm=True,
        crop_shape=(crop, crop) if crop < s.image_size else None,
        crop_is_random=True,
        spatial_softmax_num_keypoints=s.spatial_softmax_num_keypoints,
        use_separate_rgb_encoder_per_camera=True,
        down_dims=tuple(s.down_dims),
        diffusion_step_embed_dim=s.diffusion_step_embed_dim,
        noise_scheduler_type="DDPM",
        num_train_timesteps=s.num_train_timesteps,
        beta_schedule="squaredcos_cap_v2",
        num_inference_steps=s.num_train_timesteps,
        device=device,
        push_to_hub=False,
        **s.extra,
    )
