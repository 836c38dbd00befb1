"""The goal-conditioned predictor: lerobot's DiffusionPolicy plus its pre/post processors, saved and
loaded with lerobot's own ``save_pretrained`` / ``from_pretrained``; resumable DDPM training; DDIM
or DDPM sampling at inference."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Collection
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sweet_pipeline.checkpointing import CHECKPOINT, checkpoint_tensors, optimizer_step, resume, save_checkpoint
from sweet_pipeline.errors import InputError, reading
from sweet_pipeline.predictor.configuration_goal_diffusion import (
    AUX_STATE,
    AUX_STATE_NAMES,
    CURRENT_IMAGE,
    GOAL_IMAGE,
    STATE,
    WRIST_IMAGE,
    PredictorSettings,
    PredictorTrainConfig,
    make_diffusion_config,
)
from sweet_pipeline.predictor.dataset import GoalChunkDataset, images_to_tensor, to_policy_goals, to_policy_images

SETTINGS_FILE = "sweet_predictor.json"
PREPROCESSOR = "policy_preprocessor.json"
POSTPROCESSOR = "policy_postprocessor.json"


def build_policy(settings: PredictorSettings, stats: dict[str, dict[str, torch.Tensor]], device: str = "cpu"):
    """(policy, preprocessor, postprocessor) with the dataset's normalisation statistics, on ``device``
    (lerobot's preprocessor moves every batch there)."""
    from lerobot.configs.types import NormalizationMode
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    config = make_diffusion_config(settings, device)
    # proprioception by mean/std: the eef quaternion barely varies in the demos, and min/max would
    # blow a small deviation at test time up to a large input
    config.normalization_mapping = {**config.normalization_mapping, "STATE": NormalizationMode.MEAN_STD}
    policy = DiffusionPolicy(config)
    adapt_encoders(policy, settings)
    stats = dict(stats)
    aux_stats = stats.pop(AUX_STATE, None)
    if settings.aux_state_weight > 0:
        if aux_stats is None:
            raise ValueError(f"aux_state_weight = {settings.aux_state_weight}: the dataset's stats have no "
                             f"{AUX_STATE!r} (build the dataset with the same settings)")
        policy.diffusion.aux_state_head.set_standardisation(aux_stats["mean"], aux_stats["std"])
    pre, post = make_diffusion_pre_post_processors(config, dataset_stats=stats)
    return policy.to(device), pre, post


class AuxStateHead(torch.nn.Module):
    """Linear read-out of the scene state (``AUX_STATE_NAMES``) from the image features of the last
    observation step: the auxiliary loss of ``PredictorSettings.aux_state_weight``. It carries the
    labels' standardisation as buffers, so a saved predictor's head reads back in metres."""

    def __init__(self, state_dim: int, feature_dim: int) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.linear = torch.nn.Linear(feature_dim, len(AUX_STATE_NAMES))
        self.register_buffer("target_mean", torch.zeros(len(AUX_STATE_NAMES)))
        self.register_buffer("target_std", torch.ones(len(AUX_STATE_NAMES)))

    def set_standardisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.target_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.target_std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def forward(self, global_cond: torch.Tensor, n_obs_steps: int) -> torch.Tensor:
        """lerobot's global conditioning (B, n_obs * (state + features)) -> standardised scene state (B, 10)."""
        per_step = global_cond.unflatten(1, (n_obs_steps, -1))[:, -1]
        return self.linear(per_step[:, self.state_dim:])

    def loss(self, global_cond: torch.Tensor, n_obs_steps: int, labels: torch.Tensor) -> torch.Tensor:
        target = (labels.to(global_cond) - self.target_mean) / self.target_std
        return torch.nn.functional.mse_loss(self.forward(global_cond, n_obs_steps), target)


def _encoder_side(policy, settings: PredictorSettings) -> tuple[int, int]:
    # the side lerobot's own dry run sizes the pool at: resize, then crop
    return tuple(policy.config.crop_shape or policy.config.resize_shape or (settings.image_size,) * 2)


def adapt_encoders(policy, settings: PredictorSettings) -> None:
    """The settings' changes to lerobot's image encoders, made the same way when a policy is built and
    when a saved one is loaded (before its weights go in): early goal fusion, then the backbone cut."""
    if settings.goal_fusion == "early":
        from sweet_pipeline.predictor.early_fusion import EarlyFusionDiffusionModel

        policy.diffusion = EarlyFusionDiffusionModel(policy.config, _encoder_side(policy, settings))
    cut_backbone(policy, settings)
    if settings.aux_state_weight > 0:
        encoders = policy.diffusion.rgb_encoder
        encoders = encoders if isinstance(encoders, torch.nn.ModuleList) else [encoders]
        state_dim = policy.config.robot_state_feature.shape[0]
        policy.diffusion.aux_state_head = AuxStateHead(state_dim, sum(e.feature_dim for e in encoders))


def cut_backbone(policy, settings: PredictorSettings) -> None:
    """Keep the first ``settings.backbone_stages`` residual stages of each image encoder's ResNet and
    size its spatial softmax (same keypoints) to the finer map that stage leaves; nothing happens at 4
    (lerobot's own).

    lerobot's encoder is conv1 .. maxpool followed by layer1 .. layer4 (``children()[:-2]`` of the
    torchvision model), so the cut drops the last ``4 - backbone_stages`` modules."""
    from lerobot.policies.diffusion.modeling_diffusion import SpatialSoftmax
    from lerobot.policies.utils import get_output_shape

    drop = 4 - settings.backbone_stages
    if drop == 0:
        return
    side = _encoder_side(policy, settings)
    encoders = policy.diffusion.rgb_encoder
    for encoder in encoders if isinstance(encoders, torch.nn.ModuleList) else [encoders]:
        encoder.backbone = encoder.backbone[:-drop]
        # an early-fused encoder reads 6 channels and has twice the keypoints
        channels = encoder.backbone[0].in_channels
        feature_map = get_output_shape(encoder.backbone, (1, channels, *side))[1:]
        encoder.pool = SpatialSoftmax(feature_map, num_kp=encoder.pool._out_c)


def _make_ema(params: dict[str, torch.nn.Parameter], cfg: PredictorTrainConfig, checkpoint: Path, start: int):
    from diffusers.training_utils import EMAModel

    ema = EMAModel(list(params.values()), decay=0.9999, min_decay=0.0, use_ema_warmup=True, inv_gamma=1.0,
                   power=cfg.ema_power)
    if start:
        saved = checkpoint_tensors(checkpoint, "extra.ema.")
        missing = [n for n in params if n not in saved]
        if missing:
            raise ValueError(f"{checkpoint}: step-{start} checkpoint has no EMA weights for {missing[:3]} "
                             "(trained with ema_power 0?); delete it or train without EMA")
        ema.shadow_params = [saved[n].clone() for n in params]
        ema.optimization_step = start
    return ema


def _lr_at(cfg: PredictorTrainConfig, step: int) -> float:
    # warm-up then cosine decay, a pure function of the step so a resumed run follows the same curve
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1.0 + np.cos(np.pi * min(1.0, progress)))


def train_predictor(policy, preprocessor, dataset: GoalChunkDataset, variant: str, cfg: PredictorTrainConfig,
                    checkpoint_dir: Path, log: Callable[[str], None] | None = None, progress: bool = True,
                    snapshot_steps: Collection[int] = (), on_snapshot: Callable[[int], None] | None = None) -> dict:
    """DDPM training of ``policy`` on one goal variant; resumes from ``checkpoint_dir``.

    Batch ``step`` comes from an RNG seeded by (seed, step), and torch's global RNG (random crops,
    diffusion noise and timesteps) is reseeded per step, so resuming reproduces an uninterrupted run.
    ``on_snapshot(step)`` is called after each step in ``snapshot_steps`` with the weights the saved
    policy would have then (the EMA when ``cfg.ema_power`` > 0), e.g. to save an intermediate policy.
    On return ``policy`` holds those weights too.
    """
    params = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    aux_head = getattr(policy.diffusion, "aux_state_head", None)
    aux_weight = float(dataset.settings.aux_state_weight)
    if (aux_head is not None) != (aux_weight > 0):
        # a head without labels would stay untrained, labels without a head would be dropped: neither silently
        raise ValueError(f"the dataset's aux_state_weight is {aux_weight} but the policy was built "
                         f"{'with' if aux_head is not None else 'without'} an auxiliary state head: build both "
                         "from the same PredictorSettings")
    captured: dict[str, torch.Tensor] = {}
    hook = None
    if aux_weight > 0:
        # lerobot's compute_loss builds the global conditioning and hands it to the U-Net; the head reads
        # that same tensor, so the diffusion loss itself stays lerobot's
        hook = policy.diffusion.unet.register_forward_pre_hook(
            lambda _m, _args, kwargs: captured.__setitem__("cond", kwargs["global_cond"]), with_kwargs=True)
    aux_losses: list[float] = []
    opt = torch.optim.AdamW(params.values(), lr=cfg.lr, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    ckpt, start, losses = resume(checkpoint_dir, params, opt, log)
    ema = _make_ema(params, cfg, ckpt, start) if cfg.ema_power > 0 else None
    # denormal floats make CPU convolutions many times slower as weights and gradients shrink
    torch.set_flush_denormal(True)
    policy.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.steps), desc=f"predictor ({variant})", disable=not progress, initial=start,
               total=cfg.steps)
    try:
        for step in bar:
            rng = np.random.default_rng([cfg.seed, step])
            torch.manual_seed(cfg.seed * 1_000_003 + step)
            raw = dataset.sample(rng, cfg.batch_size, variant)
            aux_labels = raw.pop(AUX_STATE, None)
            batch = preprocessor(raw)
            loss, _ = policy.forward(batch)
            if aux_weight > 0:
                aux = aux_head.loss(captured.pop("cond"), policy.config.n_obs_steps, aux_labels)
                aux_losses.append(float(aux.detach()))
                loss = loss + aux_weight * aux
            losses.append(optimizer_step(loss, params, opt, _lr_at(cfg, step), cfg.grad_clip))
            if ema is not None:
                ema.step(params.values())
            if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
                extra = {f"ema.{n}": t for n, t in zip(params, ema.shadow_params)} if ema is not None else None
                save_checkpoint(ckpt, params, opt, step + 1, losses, extra_tensors=extra)
                if log:
                    recent_aux = aux_losses[-cfg.checkpoint_every:]
                    aux_note = f", auxiliary state {np.mean(recent_aux):.4f}" if recent_aux else ""
                    log(f"{variant}: step {step + 1}/{cfg.steps}, loss {np.mean(losses[-cfg.checkpoint_every:]):.4f}"
                        f"{aux_note}, {time.perf_counter() - t0:.0f} s")
            if progress and step % 20 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
            if on_snapshot and step + 1 in snapshot_steps:
                if ema is None:
                    on_snapshot(step + 1)
                else:
                    ema.store(params.values())
                    ema.copy_to(params.values())
                    on_snapshot(step + 1)
                    ema.restore(params.values())
    finally:
        if hook is not None:  # also when a step raises: the policy outlives this call
            hook.remove()
    if ema is not None:
        ema.copy_to(params.values())
    policy.eval()
    return {"losses": losses, "aux_state_losses": aux_losses, "seconds": time.perf_counter() - t0,
            "resumed_from": start, "config": asdict(cfg),
            "ema_decay_at_end": ema.get_decay(ema.optimization_step) if ema is not None else None}


def load_raw_weights(policy, checkpoint_dir: Path) -> None:
    """Replace ``policy``'s weights by the raw (not averaged) ones of the training checkpoint in
    ``checkpoint_dir``: the EMA ablation of a saved predictor, without retraining."""
    path = Path(checkpoint_dir) / CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"{checkpoint_dir}: no training checkpoint (checkpoint.safetensors)")
    raw = checkpoint_tensors(path, "param.")
    # the checkpoint holds the trainable parameters only (what train_predictor optimises)
    params = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    missing = [n for n in params if n not in raw]
    if missing:
        raise ValueError(f"{path}: not this predictor's checkpoint (no weights for {missing[:3]})")
    with torch.no_grad():
        for n, p in params.items():
            p.copy_(raw[n])


def save_predictor(directory: Path, policy, preprocessor, postprocessor, settings: PredictorSettings,
                   extra: dict | None = None) -> None:
    """lerobot's own format: config.json + model.safetensors, processor JSON + safetensors stats."""
    directory = Path(directory)
    policy.save_pretrained(directory)
    preprocessor.save_pretrained(directory, config_filename=PREPROCESSOR)
    postprocessor.save_pretrained(directory, config_filename=POSTPROCESSOR)
    (directory / SETTINGS_FILE).write_text(json.dumps({"settings": settings.to_json(), **(extra or {})}, indent=1))


def read_settings(path: Path) -> PredictorSettings:
    """The ``PredictorSettings`` a predictor was saved with; a missing, unknown or mistyped field is an
    ``InputError`` naming the file and the field."""
    from dataclasses import fields

    with reading(path, "predictor settings file (JSON)"):
        raw = json.loads(Path(path).read_text())
    if not isinstance(raw, dict) or not isinstance(raw.get("settings"), dict):
        raise InputError(path, "expected an object with a 'settings' object", field="settings")
    raw = dict(raw["settings"])
    if isinstance(raw.get("extra"), dict) and "prediction_type" in raw["extra"] and "prediction_type" not in raw:
        # saved before prediction_type was a setting of its own (it rode in extra)
        raw["extra"] = dict(raw["extra"])
        raw["prediction_type"] = raw["extra"].pop("prediction_type")
    known = {f.name for f in fields(PredictorSettings)}
    for name in sorted(set(raw) - known):
        raise InputError(path, f"unknown field (known: {', '.join(sorted(known))})", field=f"settings.{name}")
    for name in ("image_size", "down_dims", "horizon", "n_action_steps"):
        if name not in raw:
            raise InputError(path, "missing", field=f"settings.{name}")
    dims = raw["down_dims"]
    if not (isinstance(dims, list) and dims and all(isinstance(d, int) for d in dims)):
        raise InputError(path, f"expected a list of integers, got {raw['down_dims']!r}", field="settings.down_dims")
    try:
        return PredictorSettings(**{**raw, "down_dims": tuple(raw["down_dims"])})
    except (TypeError, ValueError) as exc:
        raise InputError(path, str(exc), field="settings") from exc


class GoalPolicy:
    """Inference wrapper: frames, proprioception and a goal keyframe in, an action chunk out."""

    def __init__(self, policy, preprocessor, postprocessor, settings: PredictorSettings) -> None:
        self.policy, self.pre, self.post, self.settings = policy.eval(), preprocessor, postprocessor, settings
        self.set_sampler(settings.inference_sampler, settings.num_inference_steps)

    @classmethod
    def from_pretrained(cls, directory: Path, device: str | None = None) -> GoalPolicy:
        """A saved predictor; ``device`` moves it (and its preprocessor's device step) from where it trained."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
        from lerobot.processor import PolicyProcessorPipeline
        from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

        directory = Path(directory)
        for name in ("config.json", "model.safetensors", PREPROCESSOR, POSTPROCESSOR, SETTINGS_FILE):
            if not (directory / name).exists():
                raise FileNotFoundError(f"{directory}: not a saved predictor (missing {name})")
        settings = read_settings(directory / SETTINGS_FILE)
        with reading(directory / "config.json", "lerobot DiffusionPolicy config + weights"):
            # lerobot's from_pretrained, step by step, so the encoders are fused and cut (as the settings say)
            # before the weights go in; strict, so weights of another shape are an error, not half a model
            config = PreTrainedConfig.from_pretrained(str(directory), local_files_only=True)
            policy = DiffusionPolicy(config)
            adapt_encoders(policy, settings)
            weights = directory / "model.safetensors"
            try:
                policy = DiffusionPolicy._load_as_safetensor(policy, str(weights), config.device, strict=True)
            except RuntimeError as exc:  # torch's state-dict mismatch: names the tensors, not the file
                raise InputError(weights, f"weights do not fit the model that config.json and {SETTINGS_FILE} "
                                 f"describe ({str(exc).strip()[:600]})") from exc
            policy = policy.to(config.device).eval()
        overrides = None
        if device and device != policy.config.device:
            policy.config.device = device
            policy.to(device)
            overrides = {"device_processor": {"device": device}}
        pre = PolicyProcessorPipeline.from_pretrained(str(directory), config_filename=PREPROCESSOR,
                                                      local_files_only=True, overrides=overrides)
        post = PolicyProcessorPipeline.from_pretrained(str(directory), config_filename=POSTPROCESSOR,
                                                       local_files_only=True, to_transition=policy_action_to_transition,
                                                       to_output=transition_to_policy_action)
        return cls(policy, pre, post, settings)

    def set_sampler(self, name: str, steps: int | None = None) -> None:
        """``ddpm``: the training scheduler, all its steps; ``ddim``: same betas, ``steps`` steps."""
        from diffusers import DDIMScheduler, DDPMScheduler

        model = self.policy.diffusion
        kwargs = dict(num_train_timesteps=self.settings.num_train_timesteps, beta_schedule="squaredcos_cap_v2",
                      clip_sample=True, clip_sample_range=1.0,
                      prediction_type=self.policy.config.prediction_type)
        if name == "ddpm":
            model.noise_scheduler = DDPMScheduler(**kwargs)
            model.num_inference_steps = self.settings.num_train_timesteps
        elif name == "ddim":
            model.noise_scheduler = DDIMScheduler(**kwargs)
            model.num_inference_steps = int(steps or self.settings.num_inference_steps)
        else:
            raise ValueError(f"unknown sampler {name!r} (ddpm, ddim)")
        self.sampler = name

    @property
    def image_size(self) -> int:
        return self.settings.image_size

    @torch.no_grad()
    def predict_chunk(self, frames: np.ndarray, states: np.ndarray, goal: np.ndarray,
                      generator: torch.Generator | None = None, wrist: np.ndarray | None = None) -> np.ndarray:
        """frames (n_obs, H, W, 3) uint8 oldest first, states (n_obs, 9), goal (H, W, 3) uint8, and for a
        wrist-camera predictor its eye-in-hand frames ``wrist`` (n_obs, h, w, 3) -> (n_action_steps, 7)
        actions to execute now."""
        from lerobot.utils.constants import OBS_IMAGES, OBS_STATE

        s = self.settings
        cur = images_to_tensor(to_policy_images(frames, s.image_size))[None]
        goal_t = images_to_tensor(to_policy_goals(goal[None], s))[None].expand_as(cur)
        inputs = {CURRENT_IMAGE: cur, GOAL_IMAGE: goal_t, STATE: torch.as_tensor(np.asarray(states, np.float32))[None]}
        if s.wrist_camera:
            if wrist is None:
                raise ValueError("this predictor observes the wrist camera: pass its frames as wrist=")
            inputs[WRIST_IMAGE] = images_to_tensor(to_policy_images(wrist, s.image_size))[None]
        batch = self.pre(inputs)
        model_in = {OBS_STATE: batch[STATE],
                    OBS_IMAGES: torch.stack([batch[k] for k in self.policy.config.image_features], dim=-4)}
        noise = None
        if generator is not None:
            noise = torch.randn((1, s.horizon, self.policy.config.action_feature.shape[0]), generator=generator)
        actions = self.policy.diffusion.generate_actions(model_in, noise=noise)
        return self.post(actions)[0].numpy()
