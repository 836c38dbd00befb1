"""Training chunks for the goal-conditioned predictor, and the Real / Gen / Mix goal variants.

A chunk is H actions starting at frame t inside the keyframe interval [k_{m-1}, k_m), observed
through the frame(s) up to t and conditioned on that interval's end keyframe k_m. Window starts are
t = k_{m-1}, k_{m-1} + stride, ... < k_m.

Interval-end rule: action i of a chunk is the demonstration's action t+i while t+i < k_m; beyond
the interval's end it is a copy of the interval's last action a_{k_m - 1} and is marked
``action_is_pad`` (lerobot's copy-padding, applied at the interval end instead of the episode end),
so a chunk never contains actions that already head for the next subgoal. With
``PredictorSettings.interval_padding = "hold"`` the padded actions instead hold still: every dimension
but the gripper's (the last) is zero, the gripper keeps its last command (``padded_chunk_actions``).

Final tail (``PredictorSettings.final_interval_tail``): the last subgoal has no next one, and in the
scripted Can demonstrations the task's success only holds after its keyframe (robosuite's
PickPlace wants the gripper more than 4.24 cm from the can, which the expert reaches 4-5 steps into the
retreat that follows the release keyframe; docs/BENCHMARKS.md, twenty-fifth session). With the tail on,
that interval's window starts and real actions run on to the episode's end, still conditioned on k_M.

Goal variants share the same chunks and action labels: ``real`` uses the recorded keyframe,
``gen`` a planner edit of that transition (only intervals with an edit that passed the filter; when
several passed, e.g. the single-step edit and the plan's keyframe, one is drawn per sample),
``mix`` draws each batch half real, half edited.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from sweet_pipeline.data.schema import Episode, EpisodeFormatError, finger_opening
from sweet_pipeline.keyframes.annotate import EpisodeAnnotation
from sweet_pipeline.predictor.configuration_goal_diffusion import (
    ACTION,
    AUX_STATE,
    CURRENT_IMAGE,
    GOAL_IMAGE,
    INTERVAL_PADDINGS,
    STATE,
    VARIANTS,
    WRIST_IMAGE,
    PredictorSettings,
)


def to_policy_images(frames: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3) uint8, area-resized: the one resize used for training
    frames, goal keyframes and live observations alike."""
    frames = np.asarray(frames)
    if frames.shape[1] == size:
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def to_policy_goals(goals: np.ndarray, settings: PredictorSettings) -> np.ndarray:
    """Goal keyframes as the predictor sees them: ``to_policy_images``, then low-passed to
    ``settings.goal_resolution`` (if set) and brought back to the image side, for training and
    inference alike."""
    goals = to_policy_images(goals, settings.image_size)
    r, size = settings.goal_resolution, settings.image_size
    if not r or r >= size:
        return goals
    return np.stack([cv2.resize(cv2.resize(g, (r, r), interpolation=cv2.INTER_AREA), (size, size),
                                interpolation=cv2.INTER_LINEAR) for g in goals])


def wrist_frames(episode: Episode) -> np.ndarray:
    """The episode's eye-in-hand frames, or an error naming the episode: they are rendered from its
    simulator states (``sweet_pipeline.sim.rollout.render_wrist``) before a wrist-camera predictor trains."""
    if episode.wrist_images is None or len(episode.wrist_images) != len(episode):
        have = "none" if episode.wrist_images is None else f"{len(episode.wrist_images)} for {len(episode)} steps"
        raise EpisodeFormatError(episode.source, episode.meta.get("episode_index", "-"), "wrist_images",
                                 f"a wrist-camera predictor needs one eye-in-hand frame a step ({have}); "
                                 "render them from the episode's sim_states first")
    return episode.wrist_images


def aux_state_labels(episode: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(object position (T, 3), end-effector position (T, 3), finger opening (T, 1)) of a simulated
    episode: the auxiliary state loss's labels, read at the current frame and at the goal keyframe."""
    purpose = "the predictor's auxiliary state loss (aux_state_weight > 0)"
    return (episode.require("object_pos", purpose).astype(np.float32),
            episode.require("eef_pos", purpose).astype(np.float32),
            finger_opening(episode.require("gripper_qpos", purpose)).astype(np.float32)[:, None])


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [0, 1], lerobot's image convention."""
    t = torch.from_numpy(np.ascontiguousarray(images)).float() / 255.0
    return t.movedim(-1, -3)


@dataclass(frozen=True)
class Chunk:
    episode: int  # position in the dataset's episode list
    start: int  # frame t
    step: int  # subgoal m (1-based): the interval [k_{m-1}, k_m)
    interval_start: int
    interval_end: int  # frame index of k_m, the goal
    action_end: int  # real actions stop here: k_m, or the episode's end for the last subgoal's tail


def observation_frames(t: int, n_obs_steps: int) -> np.ndarray:
    """Frame indices of the observation history at frame ``t``: the last ``n_obs_steps`` frames, the
    episode's first repeated where the history would start before it."""
    return np.clip(np.arange(t - n_obs_steps + 1, t + 1), 0, None)


def interval_chunks(annotations: list[EpisodeAnnotation], stride: int, final_tail: bool = False) -> list[Chunk]:
    """Window starts of every transition; ``final_tail``: the last one's run on to the episode's end."""
    chunks = []
    for e, ann in enumerate(annotations):
        last = len(ann.transitions) - 1
        for i, tr in enumerate(ann.transitions):
            end = ann.num_frames if final_tail and i == last else tr.end_frame
            for t in range(tr.start_frame, end, stride):
                chunks.append(Chunk(e, t, tr.step, tr.start_frame, tr.end_frame, end))
    return chunks


def padded_chunk_actions(actions: np.ndarray, start: int, horizon: int, action_end: int,
                         padding: str = "copy") -> tuple[np.ndarray, np.ndarray]:
    """The ``horizon`` action labels of a chunk starting at frame ``start`` and its ``action_is_pad`` mask:
    real actions while ``t < action_end``, then the last real action copied (``copy``) or, with
    ``hold``, that action with every dimension but the last (the gripper) zeroed."""
    if padding not in INTERVAL_PADDINGS:
        raise ValueError(f"interval padding {padding!r}: expected {' or '.join(INTERVAL_PADDINGS)}")
    frames = np.arange(start, start + horizon)
    pad = frames >= action_end
    labels = actions[np.minimum(frames, action_end - 1)].copy()
    if padding == "hold":
        labels[pad, :-1] = 0.0
    return labels, pad


class GoalChunkDataset:
    """In-memory chunks of one task's training episodes, with real and (optionally) edited goals.

    ``edited_goals`` maps (episode_index, step) to the planner's edit(s) of that transition, (H, W, 3)
    or (n, H, W, 3); transitions missing from it (filtered out) are not used by the ``gen`` variant or
    the edited half of ``mix``.
    """

    def __init__(self, episodes: list[Episode], annotations: list[EpisodeAnnotation], settings: PredictorSettings,
                 stride: int = 8, edited_goals: dict[tuple[int, int], np.ndarray] | None = None) -> None:
        if len(episodes) != len(annotations):
            raise ValueError(f"{len(episodes)} episodes but {len(annotations)} annotations")
        self.settings = settings
        size = settings.image_size
        self.frames = [to_policy_images(e.images, size) for e in episodes]
        self.wrist_frames = ([to_policy_images(wrist_frames(e), size) for e in episodes]
                             if settings.wrist_camera else None)
        self.states = [e.state.astype(np.float32) for e in episodes]
        self.actions = [e.actions.astype(np.float32) for e in episodes]
        self.episode_indices = [a.episode_index for a in annotations]
        self.aux_labels = [aux_state_labels(e) for e in episodes] if settings.aux_state_weight > 0 else None
        self.chunks = interval_chunks(annotations, stride, settings.final_interval_tail)
        self.real_goal = {(c.episode, c.step): to_policy_goals(self.frames[c.episode][c.interval_end][None],
                                                               settings)[0] for c in self.chunks}
        edited_goals = edited_goals or {}
        self.edited_goal = {}
        for c in self.chunks:
            key = (self.episode_indices[c.episode], c.step)
            if key in edited_goals and (c.episode, c.step) not in self.edited_goal:
                goals = np.asarray(edited_goals[key])
                self.edited_goal[(c.episode, c.step)] = to_policy_goals(goals.reshape(-1, *goals.shape[-3:]), settings)
        self.edited_chunks = [i for i, c in enumerate(self.chunks) if (c.episode, c.step) in self.edited_goal]

    def __len__(self) -> int:
        return len(self.chunks)

    def chunk_ids(self, variant: str) -> list[int]:
        if variant not in VARIANTS:
            raise ValueError(f"unknown predictor variant {variant!r}; known: {', '.join(VARIANTS)}")
        return list(range(len(self.chunks))) if variant == "real" else self.edited_chunks

    def item(self, chunk_id: int, edited: bool, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        c = self.chunks[chunk_id]
        s = self.settings
        obs_t = observation_frames(c.start, s.n_obs_steps)
        actions, pad = padded_chunk_actions(self.actions[c.episode], c.start, s.horizon, c.action_end,
                                            s.interval_padding)
        if edited:
            goals = self.edited_goal[(c.episode, c.step)]
            goal = goals[int(rng.integers(len(goals))) if rng is not None and len(goals) > 1 else 0]
        else:
            goal = self.real_goal[(c.episode, c.step)]
        item = {CURRENT_IMAGE: self.frames[c.episode][obs_t], GOAL_IMAGE: np.repeat(goal[None], len(obs_t), 0),
                STATE: self.states[c.episode][obs_t], ACTION: actions, "action_is_pad": pad}
        if self.wrist_frames is not None:
            item[WRIST_IMAGE] = self.wrist_frames[c.episode][obs_t]
        if self.aux_labels is not None:
            item[AUX_STATE] = self.aux_state(chunk_id)
        return item

    def aux_state(self, chunk_id: int) -> np.ndarray:
        """The auxiliary loss's labels of a chunk (``AUX_STATE_NAMES``): the object at the chunk's last
        observed frame; end effector, object and fingers at its goal keyframe (an edited goal depicts the
        same keyframe, so it shares them)."""
        c = self.chunks[chunk_id]
        obj, eef, fingers = self.aux_labels[c.episode]
        k = c.interval_end
        return np.concatenate([obj[c.start], eef[k], obj[k], fingers[k]])

    def sample(self, rng: np.random.Generator, batch_size: int, variant: str) -> dict[str, torch.Tensor]:
        """A training batch (unnormalised; images in [0, 1]) for one goal variant."""
        if variant == "mix":
            n_edit = batch_size // 2
            ids = list(rng.choice(len(self.chunks), batch_size - n_edit)) + list(
                rng.choice(self.edited_chunks, n_edit)) if self.edited_chunks else []
            edited = [False] * (batch_size - n_edit) + [True] * n_edit
        else:
            pool = self.chunk_ids(variant)
            ids = list(rng.choice(pool, batch_size)) if pool else []
            edited = [variant == "gen"] * batch_size
        if not ids:
            raise ValueError(f"variant {variant!r}: no chunk has an edited goal that passed the filter")
        items = [self.item(int(i), e, rng) for i, e in zip(ids, edited)]
        batch = {k: np.stack([it[k] for it in items]) for k in items[0]}
        out = {
            CURRENT_IMAGE: images_to_tensor(batch[CURRENT_IMAGE]),
            GOAL_IMAGE: images_to_tensor(batch[GOAL_IMAGE]),
            STATE: torch.from_numpy(batch[STATE]),
            ACTION: torch.from_numpy(batch[ACTION]),
            "action_is_pad": torch.from_numpy(batch["action_is_pad"]),
        }
        if WRIST_IMAGE in batch:
            out[WRIST_IMAGE] = images_to_tensor(batch[WRIST_IMAGE])
        if AUX_STATE in batch:
            out[AUX_STATE] = torch.from_numpy(batch[AUX_STATE])
        return out

    def stats(self) -> dict[str, dict[str, torch.Tensor]]:
        """Normalisation statistics in lerobot's layout (images: per-channel mean/std in [0, 1])."""
        def image_stats(images: np.ndarray) -> dict[str, torch.Tensor]:
            x = images.reshape(-1, 3).astype(np.float64) / 255.0
            return {"mean": torch.tensor(x.mean(0), dtype=torch.float32).reshape(3, 1, 1),
                    "std": torch.tensor(x.std(0) + 1e-6, dtype=torch.float32).reshape(3, 1, 1),
                    "min": torch.zeros(3, 1, 1), "max": torch.ones(3, 1, 1)}

        def vector_stats(x: np.ndarray) -> dict[str, torch.Tensor]:
            return {k: torch.tensor(v, dtype=torch.float32) for k, v in
                    {"mean": x.mean(0), "std": x.std(0) + 1e-6, "min": x.min(0), "max": x.max(0)}.items()}

        def positive_stats(x: np.ndarray) -> dict[str, torch.Tensor]:
            # lerobot's MEAN_STD step computes (x - mean) / std: with mean = min and std = (max - min) / 2
            # the training data lands in [0, 2] (PredictorSettings.state_normalisation)
            stats = vector_stats(x)
            return {**stats, "mean": stats["min"], "std": torch.clamp((stats["max"] - stats["min"]) / 2, min=1e-6)}

        state_stats = positive_stats if self.settings.state_normalisation == "positive" else vector_stats
        frames = np.concatenate(self.frames)
        goals = np.concatenate([np.stack(list(self.real_goal.values()))] + list(self.edited_goal.values()))
        stats = {CURRENT_IMAGE: image_stats(frames), GOAL_IMAGE: image_stats(goals),
                 STATE: state_stats(np.concatenate(self.states)), ACTION: vector_stats(np.concatenate(self.actions))}
        if self.wrist_frames is not None:
            stats[WRIST_IMAGE] = image_stats(np.concatenate(self.wrist_frames))
        if self.aux_labels is not None:
            stats[AUX_STATE] = vector_stats(np.stack([self.aux_state(i) for i in range(len(self.chunks))]))
        return stats
