"""Task-state probe: reads the gripper's and the object's image positions and whether the gripper
is closed from a frame. Trained on real frames (labels from robosuite's camera projection and the
finger joints), it scores generated keyframes on what pixels metrics miss: is the arm where it
should be, is the object where it should be, is the gripper in the right state.

Architecture: a small conv net keeping a 1/4-resolution map, two keypoint heatmaps read out by a
spatial soft-argmax (as Diffusion Policy's image encoder does), and a closed/open logit from the
features where the gripper heatmap points (``closed_readout = "gripper"``). The fingers are a few
pixels of a 128 px frame: read from the whole map's mean features, the logit learned only the
majority class (agreement 0.62-0.67 on real held-out frames: constant output).

Real frames show the arm only on the demonstrations' paths. Where a task has counterfactual exemplars
(the arm driven off the true end in simulation, ``sim.counterfactual``) their frames and exact task state
train it too (``displaced_fraction`` of each batch): trained on real frames alone it read the gripper of
those frames 6.7-7.9 px off on Square and 3.4 px on Can, against 1.2 / 0.6 px on real held-out frames, and
a cue-following error read through it was mostly its own (docs/BENCHMARKS.md). The displaced frames of
every ``DISPLACED_CHECK_EVERY``-th training episode are held back to measure that error.

Open/closed is labelled from the commanded gripper (the episode's gripper command), which is also
what a cue's colour encodes, so the probe's reading of an edit is comparable with the cue it was
drawn with.

That logit reads the arm's context more than the fingers: at 80 px the fingertips (a ~14 x 3 px strip under
the hand at 128 px, all that differs between a finger-swapped pair) are nearly gone, and on Can it read
held-out finger-swapped pairs at chance and true keyframes at 0.58. So a probe with ``finger_crop_px`` also
has a finger reader (``FingerReader``): a small CNN on a full-resolution crop centred where the heatmap puts
the gripper, trained on frames whose fingers show their label (settled real frames, finger-swapped pairs,
displaced-arm frames) and on each episode's reset frames, half-open and labelled open, before any close is
commanded (``finger_reader_frames``). Its reading is ``closed``, what every edit and keyframe is scored by; the context
logit stays as ``closed_context``, which also reads the frames where the fingers are still moving after a
command switch from the arm's pose (docs/BENCHMARKS.md, thirty-first and thirty-second sessions).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from sweet_pipeline.data.schema import Episode, before_first_close, finger_opening
from sweet_pipeline.sim.env import project_points

CLOSED_WIDTH = 0.07  # finger opening (m) below which the gripper counts as closed (open ~0.08)
DISPLACED_CHECK_EVERY = 4  # displaced frames of every 4th training episode (by rank) measure the probe, unseen


@dataclass
class ProbeConfig:
    image_size: int = 128
    # frames larger than this are area-downsampled to it first; None = native size. At 80 px 1,200 steps
    # cost about what 600 cost at 128 px and read open/closed at 0.91-0.95 on real held-out frames where
    # 128 px at 600 steps read 0.82-0.85 (the cube is ~3 px wide at 64 px: not lower; docs/BENCHMARKS.md)
    input_size: int | None = 80
    channels: int = 32
    steps: int = 1200
    batch_size: int = 32
    lr: float = 2e-3
    seed: int = 0
    # "gripper": the closed logit from the features pooled by the gripper heatmap; "mean": from the whole
    # feature map (probes saved before the field existed)
    closed_readout: str = "gripper"
    # share of each batch drawn from displaced-arm (counterfactual) frames, when any are given
    displaced_fraction: float = 0.25
    # share of each batch drawn from finger-swapped pairs (``sim.finger_swaps``), both members of a pair
    # together, when any are given: the only frames where nothing but the fingers tells open from closed
    finger_pair_fraction: float = 0.25
    # the finger reader's crop side in pixels of an ``image_size`` frame (a multiple of 4); None = no finger
    # reader, open/closed from the context logit (probes saved before it existed)
    finger_crop_px: int | None = None
    finger_steps: int = 3000
    finger_batch_size: int = 64
    # shares of a finger-reader batch from whole finger-swapped pairs and from displaced-arm frames
    finger_pair_fraction_of_crops: float = 0.5
    finger_displaced_fraction_of_crops: float = 0.25
    # uniform jitter of the crop centre in training: the heatmap reads real grippers 0.5-1.4 px off
    finger_jitter_px: float = 2.0

    def __post_init__(self) -> None:
        if self.closed_readout not in ("gripper", "mean"):
            raise ValueError(f"closed_readout must be 'gripper' or 'mean', got {self.closed_readout!r}")
        if not 0.0 <= self.displaced_fraction < 1.0:
            raise ValueError(f"displaced_fraction must be in [0, 1), got {self.displaced_fraction}")
        if not 0.0 <= self.finger_pair_fraction < 1.0 - self.displaced_fraction:
            raise ValueError(f"finger_pair_fraction must be in [0, 1 - displaced_fraction), got "
                             f"{self.finger_pair_fraction} with displaced_fraction {self.displaced_fraction}")
        if self.finger_crop_px is not None and (self.finger_crop_px < 8 or self.finger_crop_px % 4):
            raise ValueError(f"finger_crop_px must be a multiple of 4 of at least 8, got {self.finger_crop_px}")
        if not 0.0 <= self.finger_pair_fraction_of_crops + self.finger_displaced_fraction_of_crops < 1.0:
            raise ValueError("finger_pair_fraction_of_crops + finger_displaced_fraction_of_crops must be in [0, 1), "
                             f"got {self.finger_pair_fraction_of_crops} + {self.finger_displaced_fraction_of_crops}")


class FingerReader(nn.Module):
    """Open/closed from a ``crop_px`` crop around the gripper: four 3x3 convolutions at full resolution and a
    flat head over the 1/4-resolution map, which keeps where in the crop the fingertips are (with global pooling
    instead, one of two Can seeds never found them: docs/BENCHMARKS.md)."""

    def __init__(self, crop_px: int) -> None:
        super().__init__()
        self.crop_px = crop_px
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1), nn.GELU(), nn.Conv2d(32, 32, 3, padding=1), nn.GELU(), nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 3, padding=1), nn.GELU(), nn.MaxPool2d(2), nn.Conv2d(64, 64, 3, padding=1), nn.GELU(),
            nn.Conv2d(64, 16, 1), nn.GELU(), nn.Flatten(), nn.Linear(16 * (crop_px // 4) ** 2, 1))

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        """crops (B, 3, crop_px, crop_px) in [0, 1] -> closed logit (B,)."""
        return self.net(crops).squeeze(-1)


def gripper_crops(frames: np.ndarray, points: np.ndarray, size: int, jitter_px: float = 0.0,
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """(n, size, size, 3) crops of ``frames`` (n, H, W, 3) centred on ``points`` (n, 2) normalised (x, y), each
    centre moved by up to ``jitter_px`` at random; zero-padded where a crop leaves the frame."""
    side = frames.shape[1]
    padded = np.pad(frames, ((0, 0), (size, size), (size, size), (0, 0)))
    centres = np.asarray(points, np.float64) * side + size
    if jitter_px:
        centres = centres + (rng or np.random.default_rng()).uniform(-jitter_px, jitter_px, centres.shape)
    corners = np.clip(np.round(centres - size / 2).astype(int), 0, side + size)
    out = np.empty((len(frames), size, size, 3), np.uint8)
    for i, (x0, y0) in enumerate(corners):
        out[i] = padded[i, y0:y0 + size, x0:x0 + size]
    return out


class TaskStateProbe(nn.Module):
    def __init__(self, cfg: ProbeConfig) -> None:
        super().__init__()
        c = cfg.channels
        self.cfg = cfg
        self.features = nn.Sequential(
            nn.Conv2d(3, c, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1), nn.GELU(),
            nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(2 * c, 2 * c, 3, padding=1), nn.GELU(),
            nn.Conv2d(2 * c, 2 * c, 3, padding=1), nn.GELU(),
        )
        self.heatmaps = nn.Conv2d(2 * c, 2, 1)
        self.closed = nn.Linear(2 * c, 1)
        self.fingers = FingerReader(cfg.finger_crop_px) if cfg.finger_crop_px else None

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images (B, 3, H, W) in [0, 1] -> points (B, 2, 2) normalised (x, y), closed logit (B,)."""
        if self.cfg.input_size and images.shape[-1] > self.cfg.input_size:
            images = F.interpolate(images, size=(self.cfg.input_size,) * 2, mode="area")
        f = self.features(images)
        b, _, h, w = f.shape
        heat = self.heatmaps(f).flatten(2).softmax(-1).view(b, 2, h, w)
        ys = (torch.arange(h, dtype=f.dtype) + 0.5) / h
        xs = (torch.arange(w, dtype=f.dtype) + 0.5) / w
        points = torch.stack([(heat.sum(2) * xs).sum(-1), (heat.sum(3) * ys).sum(-1)], dim=-1)
        if self.cfg.closed_readout == "gripper":
            # detached: the open/closed loss must not pull the gripper keypoint toward what is easy to classify
            pooled = (f * heat[:, :1].detach()).sum((2, 3))
        else:
            pooled = f.mean((2, 3))
        return points, self.closed(pooled).squeeze(-1)


def probe_labels(episode: Episode, camera_matrix: np.ndarray, image_size: int,
                 closed_from: str = "command") -> dict[str, np.ndarray]:
    """Per-frame labels: gripper and object image points (normalised), gripper closed (0/1), from the
    gripper command (``closed_from="command"``, what cue colours encode) or the finger opening
    (``"fingers"``, below ``CLOSED_WIDTH``)."""
    grip = project_points(episode.eef_pos, camera_matrix, image_size) / image_size
    obj = project_points(episode.require("object_pos", "the task-state probe"), camera_matrix, image_size) / image_size
    if closed_from == "command":
        closed = np.asarray(episode.gripper_command) > 0.0  # annotate.gripper_closed's rule, every frame
    elif closed_from == "fingers":
        closed = finger_opening(episode.gripper_qpos) < CLOSED_WIDTH
    else:
        raise ValueError(f"closed_from must be 'command' or 'fingers', got {closed_from!r}")
    return {"points": np.stack([grip, obj], axis=1).astype(np.float32), "closed": np.asarray(closed, np.float32)}


def fingers_show_command(episode: Episode) -> np.ndarray:
    """(T,) bool: frames whose fingers show the commanded gripper state (``probe_labels``' two rules agree).
    The rest are the ~6-8 frames after each command switch while the fingers move, and an episode's first
    frames, whose half-open fingers read as closed: 13-17 % of held-out frames (docs/BENCHMARKS.md)."""
    commanded = np.asarray(episode.gripper_command) > 0.0
    return (finger_opening(episode.gripper_qpos) < CLOSED_WIDTH) == commanded


def finger_reader_frames(episode: Episode) -> np.ndarray:
    """(T,) bool: the real frames the finger reader learns open/closed from: those whose fingers show the command
    (``fingers_show_command``) and the reset frames before the episode's first close command. At reset the
    fingers are half-open (~0.04 m, under ``CLOSED_WIDTH``) and open over ~6 frames; the command is open and the
    hand holds nothing. Left out, the reader read those frames closed (24 of Can's 80 unsettled real held-out
    frames; docs/BENCHMARKS.md, thirty-fourth session)."""
    return fingers_show_command(episode) | before_first_close(episode.gripper_command)


def transition_truth(episodes: list[Episode], transitions: list, camera_matrix: np.ndarray,
                     image_size: int) -> dict[str, np.ndarray]:
    """The truth a generated keyframe is scored against, for each transition (anything with
    ``episode_index``, ``start_frame``, ``end_frame``): ``end_points`` / ``start_points`` (n, 2, 2)
    gripper and object image points (normalised) at its end / start frame, ``end_closed`` (n,)."""
    needed = {t.episode_index for t in transitions}
    labels = {e.meta["episode_index"]: probe_labels(e, camera_matrix, image_size) for e in episodes
              if e.meta["episode_index"] in needed}
    missing = sorted(needed - set(labels))
    if missing:
        raise ValueError(f"transition_truth: no episode for episode_index {missing[:5]}")
    return {"end_points": np.stack([labels[t.episode_index]["points"][t.end_frame] for t in transitions]),
            "start_points": np.stack([labels[t.episode_index]["points"][t.start_frame] for t in transitions]),
            "end_closed": np.array([labels[t.episode_index]["closed"][t.end_frame] for t in transitions])}


def displaced_check_mask(episode_indices: list[int] | np.ndarray) -> np.ndarray:
    """Which displaced frames measure the probe rather than train it: those of every
    ``DISPLACED_CHECK_EVERY``-th episode by rank (none when there are fewer episodes than that)."""
    episode_indices = np.asarray(episode_indices)
    ranks = {e: r for r, e in enumerate(sorted(set(episode_indices.tolist())))}
    if len(ranks) < DISPLACED_CHECK_EVERY:
        return np.zeros(len(episode_indices), bool)
    return np.array([ranks[e] % DISPLACED_CHECK_EVERY == DISPLACED_CHECK_EVERY - 1 for e in episode_indices.tolist()],
                    bool)


def _optimiser_step(opt: torch.optim.Optimizer, sched, loss: torch.Tensor) -> float:
    """One step of ``opt`` and ``sched`` on ``loss``; returns the loss."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    return loss.item()


def train_probe(images: np.ndarray, points: np.ndarray, closed: np.ndarray, cfg: ProbeConfig,
                progress: bool = True, log=None,
                displaced: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                finger_pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                settled: np.ndarray | None = None, reader_in_thread: bool = True,
                ) -> tuple[TaskStateProbe, list[float]]:
    """Train on real frames (images (N, H, W, 3) uint8, points (N, 2, 2) normalised, closed (N,) 0/1) and,
    given ``displaced`` (the same three for counterfactual frames), on those for ``cfg.displaced_fraction``
    of each batch; given ``finger_pairs`` (the same three, pairs in adjacent rows: ``sim.finger_swaps``), on
    whole pairs for ``cfg.finger_pair_fraction`` of it. A NaN in a ``closed`` array leaves that frame out of
    the open/closed loss only: e.g. the frames after a gripper command switch while the fingers still move,
    where the commanded state is not what the frame shows.

    With ``cfg.finger_crop_px`` the finger reader is also trained (``train_finger_reader``) on the real frames
    marked in ``settled`` (N,) bool (``finger_reader_frames``: those whose fingers show their label, and the reset
    frames; all where None), the pairs and the displaced frames. The two share no weights and no random stream,
    so the reader trains in a second thread beside the keypoints (a lone data worker's probe otherwise left a
    core idle for ~15 min) and the weights are bit for bit those of training them one after the other
    (``reader_in_thread=False``, the order before). The losses returned are the keypoint-and-context phase's."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = TaskStateProbe(cfg)
    reader_job = reader_rng = None

    def train_reader(generator: torch.Generator | None, stop: threading.Event | None = None) -> list[float]:
        keep = (np.ones(len(images), bool) if settled is None else np.asarray(settled, bool)) & ~np.isnan(closed)
        return train_finger_reader(
            model.fingers, cfg, (images[keep], points[keep, 0], closed[keep]),
            finger_pairs=None if finger_pairs is None else (finger_pairs[0], finger_pairs[1][:, 0], finger_pairs[2]),
            displaced=None if displaced is None else (displaced[0], displaced[1][:, 0], displaced[2]),
            progress=progress, log=log, generator=generator, stop=stop)

    stop_reader = threading.Event()
    if model.fingers is not None and reader_in_thread:
        # the reader's own generator, seeded as train_finger_reader seeds the global one when run alone
        reader_rng = torch.Generator().manual_seed(cfg.seed)
        reader_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="finger-reader")
        reader_job = reader_pool.submit(train_reader, reader_rng, stop_reader)
        reader_pool.shutdown(wait=False)
    try:
        losses = _train_keypoints(model, cfg, images, points, closed, rng, displaced, finger_pairs, progress, log)
    except BaseException:
        stop_reader.set()  # the reader's thread stops within a step: a failed probe does not wait out its minutes
        raise
    if reader_job is not None:
        reader_job.result()  # re-raises the reader's error, if any
        # leave the global generator where the sequential reader left it
        torch.set_rng_state(reader_rng.get_state())
    elif model.fingers is not None:
        train_reader(None)
    return model.eval(), losses


def _train_keypoints(model: TaskStateProbe, cfg: ProbeConfig, images: np.ndarray, points: np.ndarray,
                     closed: np.ndarray, rng: np.random.Generator, displaced, finger_pairs, progress: bool,
                     log) -> list[float]:
    """``train_probe``'s keypoint-and-context phase: ``cfg.steps`` steps; returns the losses."""
    # the keypoint phase's optimiser leaves the reader alone (it had no gradient here anyway): its zero_grad and
    # step must not touch the weights the reader's thread is training
    reader_ids = {id(q) for q in model.fingers.parameters()} if model.fingers is not None else set()
    opt = torch.optim.AdamW([q for q in model.parameters() if id(q) not in reader_ids], lr=cfg.lr,
                            weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps)
    n_displaced = round(cfg.batch_size * cfg.displaced_fraction) if displaced is not None and len(displaced[0]) else 0
    n_pairs = round(cfg.batch_size * cfg.finger_pair_fraction / 2) if finger_pairs is not None and len(
        finger_pairs[0]) else 0
    if n_pairs and len(finger_pairs[0]) % 2:
        raise ValueError(f"finger_pairs: {len(finger_pairs[0])} frames, not whole pairs")
    losses = []
    for step in tqdm(range(cfg.steps), desc="task-state probe", disable=not progress):
        idx = rng.integers(0, len(images), cfg.batch_size - n_displaced - 2 * n_pairs)
        frames, target_points, target_closed = images[idx], points[idx], closed[idx]
        extras = []
        if n_displaced:
            extras.append((displaced, rng.integers(0, len(displaced[0]), n_displaced)))
        if n_pairs:
            first = 2 * rng.integers(0, len(finger_pairs[0]) // 2, n_pairs)
            extras.append((finger_pairs, np.stack([first, first + 1], 1).ravel()))
        for (extra_frames, extra_points, extra_closed), extra in extras:
            frames = np.concatenate([frames, extra_frames[extra]])
            target_points = np.concatenate([target_points, extra_points[extra]])
            target_closed = np.concatenate([target_closed, extra_closed[extra]])
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
        # brightness jitter: generated frames are slightly off in tone; the probe must not care
        x = (x * torch.empty(len(x), 1, 1, 1).uniform_(0.9, 1.1)).clamp(0, 1)
        p, logit = model(x)
        # position error in pixels plus the open/closed term weighted up (it is small beside pixels)
        # a NaN closed label is a frame that teaches positions only (``train_probe``'s docstring)
        closed_t = torch.from_numpy(target_closed.astype(np.float32))
        labelled = ~torch.isnan(closed_t)
        closed_loss = F.binary_cross_entropy_with_logits(logit[labelled], closed_t[labelled]) if labelled.any() \
            else logit.sum() * 0.0
        loss = F.smooth_l1_loss(p * cfg.image_size, torch.from_numpy(target_points) * cfg.image_size) + \
            5.0 * closed_loss
        losses.append(_optimiser_step(opt, sched, loss))
        if log and (step + 1) % 250 == 0:
            log(f"probe step {step + 1}/{cfg.steps}: loss {np.mean(losses[-250:]):.3f}")
    return losses


def train_finger_reader(reader: FingerReader, cfg: ProbeConfig, real: tuple[np.ndarray, np.ndarray, np.ndarray],
                        finger_pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                        displaced: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                        progress: bool = True, log=None, generator: torch.Generator | None = None,
                        stop: threading.Event | None = None) -> list[float]:
    """Train ``reader`` in place on crops around the true gripper point (jittered by ``cfg.finger_jitter_px``) of
    three sources, each (frames (n, H, W, 3) uint8, gripper points (n, 2) normalised, closed (n,) 0/1): real frames
    whose fingers show their label, finger-swapped pairs (adjacent rows; ``cfg.finger_pair_fraction_of_crops`` of
    each batch) and displaced-arm frames (``cfg.finger_displaced_fraction_of_crops``). Its torch random draws come
    from ``generator`` (for training beside another model), else from the global generator seeded with
    ``cfg.seed``. ``stop``, once set, ends the training at the next step (the model it trains beside failed).
    Returns the losses."""
    if generator is None:
        torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.AdamW(reader.parameters(), lr=cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.finger_steps)
    batch = cfg.finger_batch_size
    n_pairs = round(batch * cfg.finger_pair_fraction_of_crops / 2) if finger_pairs is not None and len(
        finger_pairs[0]) else 0
    if n_pairs and len(finger_pairs[0]) % 2:
        raise ValueError(f"finger_pairs: {len(finger_pairs[0])} frames, not whole pairs")
    n_displaced = round(batch * cfg.finger_displaced_fraction_of_crops) if displaced is not None and len(
        displaced[0]) else 0
    n_real = batch - 2 * n_pairs - n_displaced if len(real[0]) else 0
    if n_real + 2 * n_pairs + n_displaced == 0:
        raise ValueError("train_finger_reader: no frames to train on")
    losses = []
    reader.train()
    for step in tqdm(range(cfg.finger_steps), desc="finger reader", disable=not progress):
        if stop is not None and stop.is_set():
            break
        parts = [(real, rng.integers(0, len(real[0]), n_real))]
        if n_pairs:
            first = 2 * rng.integers(0, len(finger_pairs[0]) // 2, n_pairs)
            parts.append((finger_pairs, np.stack([first, first + 1], 1).ravel()))
        if n_displaced:
            parts.append((displaced, rng.integers(0, len(displaced[0]), n_displaced)))
        frames = np.concatenate([src[0][i] for src, i in parts])
        centres = np.concatenate([src[1][i] for src, i in parts])
        closed = np.concatenate([src[2][i] for src, i in parts]).astype(np.float32)
        x = torch.from_numpy(gripper_crops(frames, centres, reader.crop_px, cfg.finger_jitter_px, rng))
        x = x.permute(0, 3, 1, 2).float() / 255.0
        x = (x * torch.empty(len(x), 1, 1, 1).uniform_(0.9, 1.1, generator=generator)).clamp(0, 1)  # as the probe's
        loss = F.binary_cross_entropy_with_logits(reader(x), torch.from_numpy(closed))
        losses.append(_optimiser_step(opt, sched, loss))
        if log and (step + 1) % 500 == 0:
            log(f"finger reader step {step + 1}/{cfg.finger_steps}: loss {np.mean(losses[-500:]):.3f}")
    reader.eval()
    return losses


@torch.no_grad()
def read_task_state(model: TaskStateProbe, images: np.ndarray, batch: int = 64) -> dict[str, np.ndarray]:
    """``points`` (N, 2, 2) normalised gripper and object, ``closed`` (N,) bool: what the fingers show where the
    probe has a finger reader (read from a crop at its own gripper point), else the context logit's reading;
    ``closed_context`` (N,) bool: the context logit's reading."""
    fingers = getattr(model, "fingers", None)  # any module returning (points, logit) reads as a probe
    pts, closed, context = [], [], []
    for i in range(0, len(images), batch):
        chunk = np.ascontiguousarray(images[i:i + batch])
        p, logit = model(torch.from_numpy(chunk).permute(0, 3, 1, 2).float() / 255.0)
        pts.append(p.numpy())
        context.append((logit > 0).numpy())
        if fingers is not None:
            if chunk.shape[1] != model.cfg.image_size:  # the crop side is in pixels of an image_size frame
                chunk = np.stack([cv2.resize(f, (model.cfg.image_size,) * 2, interpolation=cv2.INTER_AREA)
                                  for f in chunk])
            crops = torch.from_numpy(gripper_crops(chunk, p[:, 0].numpy(), fingers.crop_px))
            closed.append((fingers(crops.permute(0, 3, 1, 2).float() / 255.0) > 0).numpy())
    context = np.concatenate(context)
    return {"points": np.concatenate(pts), "closed": np.concatenate(closed) if closed else context,
            "closed_context": context}


def task_state_error(model: TaskStateProbe, images: np.ndarray, true_points: np.ndarray, true_closed: np.ndarray,
                     image_size: int, settled: np.ndarray | None = None) -> dict[str, float]:
    """Pixel errors of gripper and object positions read from ``images`` against the truth, and gripper
    open/closed agreement: of ``closed`` (the finger reader where there is one) and of the context logit; with
    ``settled`` (N,) bool (frames whose fingers show their label), both also on those frames only."""
    read = read_task_state(model, images)
    err = np.linalg.norm((read["points"] - true_points) * image_size, axis=-1)  # (N, 2) px
    truth = np.asarray(true_closed) > 0.5
    out = {
        "gripper_px": float(err[:, 0].mean()),
        "object_px": float(err[:, 1].mean()),
        "task_state_error": float(err.mean()),
        "gripper_state_agreement": float((read["closed"] == truth).mean()),
        "context_state_agreement": float((read["closed_context"] == truth).mean()),
    }
    if settled is not None and np.any(settled):
        settled = np.asarray(settled, bool)
        out["settled_frames"] = int(settled.sum())
        out["gripper_state_agreement_settled"] = float((read["closed"][settled] == truth[settled]).mean())
        out["context_state_agreement_settled"] = float((read["closed_context"][settled] == truth[settled]).mean())
    return out


def save_probe(model: TaskStateProbe, directory: Path) -> None:
    import json

    from safetensors.torch import save_file

    save_file(model.state_dict(), str(Path(directory) / "probe.safetensors"))
    (Path(directory) / "probe_config.json").write_text(json.dumps(asdict(model.cfg)))


UNAVAILABLE_FILE = "probe_unavailable.json"


def mark_probe_unavailable(directory: Path, reason: str) -> None:
    """Record that no probe could be trained (recorded episodes have no object positions to learn from)."""
    import json

    (Path(directory) / UNAVAILABLE_FILE).write_text(json.dumps({"reason": reason}))


def probe_unavailable_reason(directory: Path) -> str | None:
    import json

    path = Path(directory) / UNAVAILABLE_FILE
    return json.loads(path.read_text())["reason"] if path.exists() else None


def load_probe(directory: Path) -> TaskStateProbe | None:
    """The trained probe, or None where the task's probe is unavailable (then task-state metrics are
    reported as unavailable, never estimated some other way)."""
    import json

    from safetensors.torch import load_file

    if probe_unavailable_reason(directory) is not None:
        return None

    # fields absent from an older probe's config take the values it was trained with
    saved = json.loads((Path(directory) / "probe_config.json").read_text())
    cfg = ProbeConfig(**{"closed_readout": "mean", "finger_crop_px": None, **saved})
    model = TaskStateProbe(cfg)
    model.load_state_dict(load_file(str(Path(directory) / "probe.safetensors")))
    return model.eval()
