"""Configuration of the goal-conditioned action predictor: LeRobot's DiffusionConfig with the goal
keyframe as a second image feature encoded by its own ResNet (``use_separate_rgb_encoder_per_camera``),
so the current frame and the goal are encoded independently and concatenated, as in the paper; or, with
``goal_fusion = "early"``, both through one ResNet stacked on channels (``early_fusion.py``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from sweet_pipeline.data.schema import ACTION_DIM, STATE_NAMES
from sweet_pipeline.settings import check_settings, setting

CURRENT_IMAGE = "observation.images.agentview"
GOAL_IMAGE = "observation.images.goal"
WRIST_IMAGE = "observation.images.wrist"  # the eye-in-hand view, when the predictor observes it
STATE = "observation.state"
ACTION = "action"
# training-only labels of the auxiliary state loss (never an input of the policy, never normalised by lerobot)
AUX_STATE = "aux.scene_state"
AUX_STATE_NAMES = ["object_x", "object_y", "object_z", "goal_eef_x", "goal_eef_y", "goal_eef_z",
                   "goal_object_x", "goal_object_y", "goal_object_z", "goal_finger_opening"]
VARIANTS = ("real", "gen", "mix")  # which goal keyframes the predictor trains on
INTERVAL_PADDINGS = ("copy", "hold")  # PredictorSettings.interval_padding: labels past an interval's end


@dataclass
class PredictorSettings:
    """The predictor's architecture and sampler: the sizes that decide cost on a CPU; everything else is
    lerobot's Diffusion Policy default. The pipeline's ``[<profile>.predictor]`` section is these fields."""

    image_size: int = setting(84, "side the predictor sees frames and goals at (INTER_AREA resize)", ge=16, le=1024)
    crop_ratio: float = setting(0.9, "random crop (training) / centre crop (inference) side as a fraction of "
                                "the image; 1 = no crop", gt=0, le=1)
    # A small planner's edits are speckled ghosts of the arm: coarse, they keep where the arm and object
    # are and look like real keyframes, so one goal encoder can read both.
    goal_resolution: int = setting(0, "low-pass goal keyframes to this side (area-downsampled, then bilinear "
                                   "back to image_size) before the goal encoder; 0 = full detail", ge=0)
    # Diffusion Policy's robomimic setting: agentview and eye-in-hand. From agentview alone a Can grasp
    # closed 4-6 cm short along the camera's depth axis (docs/BENCHMARKS.md, sixteenth session).
    wrist_camera: bool = setting(False, "also observe robosuite's eye-in-hand camera (its own encoder, same "
                                 "side): frames rendered from the episodes' simulator states")
    # Two ResNets were most of a CPU training step (docs/BENCHMARKS.md); stacked, the first convolution
    # sees where frame and goal differ (sweet_pipeline/predictor/early_fusion.py)
    goal_fusion: str = setting("separate", "how the goal keyframe meets the current frame: separate (one "
                               "ResNet each, features concatenated: the paper's) or early (one ResNet over "
                               "their 6-channel stack, twice the keypoints: half the encoder cost)",
                               choices=("separate", "early"))
    vision_backbone: str = setting("resnet18", "torchvision backbone of each image encoder (from scratch)")
    # At 64 px ResNet-18's last stage sees a 2 x 2 map: the spatial softmax then has four places to put a
    # keypoint, and that stage costs ~40 % of a training step at ~8 GFLOP/s (docs/BENCHMARKS.md).
    backbone_stages: int = setting(4, "residual stages of the ResNet backbone kept (4 = lerobot's whole "
                                   "backbone, 3 drops layer4: a feature map twice as fine, fewer FLOPs)", ge=1, le=4)
    spatial_softmax_num_keypoints: int = setting(32, "keypoints of each encoder's spatial softmax", ge=1)
    down_dims: tuple[int, ...] = setting((64, 128, 256), "U-Net widths", ge=1)
    diffusion_step_embed_dim: int = setting(64, "diffusion-step embedding width", ge=1)
    # the scripted Can demos reach robosuite's success only in the retreat after the release keyframe, so
    # chunks that stop at the keyframe never show a success (docs/BENCHMARKS.md, twenty-fifth session)
    final_interval_tail: bool = setting(False, "the last subgoal's training chunks run on past its keyframe to "
                                        "the episode's end (the experts' retreat), still conditioned on that "
                                        "keyframe; off = they stop at it, as every other interval does")
    # Diffusion's noise-prediction loss reaches the encoder only through the U-Net, and a Can grasp needs
    # the can placed to ~1 cm: a linear read-out of a trained encoder's features put it 7-9 cm off in the
    # current frame (docs/BENCHMARKS.md, twenty-sixth session). Sim labels supervise the features directly.
    aux_state_weight: float = setting(0.0, "weight of an auxiliary training loss: a linear head on the image "
                                      "features regresses the object's position now and the end effector's "
                                      "and object's positions and the finger opening at the goal keyframe "
                                      "(labels from simulated episodes, standardised; training only, the "
                                      "policy's inputs are unchanged); 0 = lerobot's diffusion loss alone", ge=0)
    # lerobot's U-Net takes the global conditioning through FiLM encoders that start with a Mish, which is
    # nearly flat (and not monotonic) below zero: a mean/std-normalised eef position on the negative side
    # of its range barely reaches the U-Net. On Can with the true object position as input, the policy
    # ignored the can (3/20 trials); with inputs in [0, 2], 9/20 (docs/BENCHMARKS.md, thirty-seventh session)
    # lerobot trains on its padded labels (do_mask_loss_for_padding = False): with copy padding a chunk
    # that starts near its keyframe teaches "keep making the last move", and the Can state policy
    # overshot the goal by 2 cm (28/40 + 16/40); with hold, 39/40 + 40/40 (docs/BENCHMARKS.md, 39th session)
    interval_padding: str = setting("copy", "action labels past an interval's end (marked action_is_pad): "
                                    "copy (the interval's last action repeated, lerobot's copy padding) or "
                                    "hold (every action dimension but the last, the gripper, zeroed: stay "
                                    "put with the gripper's last command; for delta or velocity actions "
                                    "such as robosuite's OSC_POSE, not absolute ones)",
                                    choices=INTERVAL_PADDINGS)
    state_normalisation: str = setting("mean_std", "how proprioception is normalised before the U-Net: mean_std "
                                       "(lerobot's) or positive (min -> 0, max -> 2 over the training data, so "
                                       "the conditioning's first Mish sees no negative inputs)",
                                       choices=("mean_std", "positive"))
    n_obs_steps: int = setting(1, "observation frames per action chunk", ge=1)
    horizon: int = setting(16, "actions per predicted chunk", ge=1)
    n_action_steps: int = setting(8, "actions of each chunk executed before predicting again", ge=1)
    num_train_timesteps: int = setting(100, "DDPM steps, squared-cosine schedule (paper: 100)", ge=1, le=1000)
    prediction_type: str = setting("epsilon", "what the U-Net predicts: epsilon (the paper) or sample (the "
                                   "clean action chunk)", choices=("epsilon", "sample"))
    inference_sampler: str = setting("ddim", "inference sampler: ddim, or ddpm (all num_train_timesteps "
                                     "steps)", choices=("ddim", "ddpm"))
    num_inference_steps: int = setting(10, "DDIM steps per action chunk", ge=1, le=1000)
    extra: dict = setting(help="any other lerobot DiffusionConfig field, passed through", default_factory=dict)

    def __post_init__(self) -> None:
        self.down_dims = tuple(self.down_dims)
        check_settings(self)
        if self.backbone_stages < 4 and not self.vision_backbone.startswith("resnet"):
            raise ValueError(f"backbone_stages = {self.backbone_stages}: stages can be cut from a ResNet only, "
                             f"not {self.vision_backbone!r}")
        named = sorted(set(self.extra) & {f.name for f in fields(self)})
        if named:
            raise ValueError(f"extra names {named}: set them as settings of their own")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(f"n_action_steps = {self.n_action_steps}: at most horizon - n_obs_steps + 1 = "
                             f"{self.horizon - self.n_obs_steps + 1}")

    def to_json(self) -> dict:
        return asdict(self)

    def training_json(self) -> dict:
        """The settings that change the trained weights: ``to_json`` without the inference-only ones, so
        a checkpoint trained once serves any chunk length or sampler."""
        return {k: v for k, v in self.to_json().items() if k not in INFERENCE_ONLY_SETTINGS
                and not (k in ADDED_LATER and v == ADDED_LATER[k])}


# read at inference only (lerobot's training loss uses horizon and n_obs_steps, and this house's chunk
# sampler ignores DiffusionConfig.drop_n_last_frames): changing one must not retrain a predictor
INFERENCE_ONLY_SETTINGS = ("n_action_steps", "inference_sampler", "num_inference_steps")
# settings added after predictors were trained, with the value those predictors had: left out of the
# training key at that value, so checkpoints and stores from before keep their key (and stay fresh)
ADDED_LATER = {"state_normalisation": "mean_std", "interval_padding": "copy"}


@dataclass
class PredictorTrainConfig:
    """How the predictor trains (AdamW, betas (0.95, 0.999), weight decay 1e-6: lerobot's Diffusion Policy
    preset; warm-up then cosine decay). The pipeline's ``[<profile>.predictor_training]`` section."""

    steps: int = setting(3000, "training steps per goal variant", ge=1)
    batch_size: int = setting(32, "training batch size", ge=1)
    lr: float = setting(1e-4, "AdamW peak learning rate", gt=0, le=1)
    warmup: int | None = setting(None, "linear warm-up steps; unset = min(200, steps // 10)", ge=1)
    seed: int = setting(0, "seed of the policy's initialisation, batches and diffusion noise", ge=0)
    checkpoint_every: int = setting(100, "steps between resumable checkpoints (at most steps)", ge=1)
    grad_clip: float = setting(10.0, "gradient-norm clip", gt=0)
    ema_power: float = setting(0.0, "EMA of the weights (Diffusion Policy's, via diffusers' EMAModel): decay "
                               "1 - (1 + step)^-power, at most 0.9999; 0.75 is Diffusion Policy's; 0 = no EMA "
                               "(measured no gain under the cosine schedule). The saved policy carries the "
                               "average, the checkpoint both", ge=0, le=1)

    def __post_init__(self) -> None:
        check_settings(self)
        if self.warmup is None:
            self.warmup = min(200, max(1, self.steps // 10))
        self.checkpoint_every = min(self.checkpoint_every, self.steps)


def make_diffusion_config(settings: PredictorSettings, device: str = "cpu"):
    """A lerobot ``DiffusionConfig`` for current frame + goal keyframe (+ eye-in-hand frame) +
    proprioception -> actions."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    s = settings
    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, s.image_size, s.image_size))
    crop = int(s.image_size * s.crop_ratio)
    images = {CURRENT_IMAGE: image, GOAL_IMAGE: image, **({WRIST_IMAGE: image} if s.wrist_camera else {})}
    return DiffusionConfig(
        input_features={**images, STATE: PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_NAMES),))},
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
        prediction_type=s.prediction_type,
        device=device,
        push_to_hub=False,
        **s.extra,
    )
