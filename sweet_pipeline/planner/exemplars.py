"""Exemplar bank for retrieval-initialised editing (SDEdit from a retrieved keyframe).

The planner's training transitions (source keyframe, end keyframe, subtask prompt) are kept with the
LoRA. At planning time, for each frame to edit, the bank returns the end keyframe of the training
transition with the same prompt whose source frame is nearest in pixel space; the editor then starts
its flow from that keyframe noised to ``strength`` instead of from pure noise, and denoises it
conditioned on the actual frame, the prompt and the cue.

Why: at this CPU budget (~1,000 training steps) the editor samples from noise as speckled ghosts of
the arm (docs/BENCHMARKS.md), while the scenes are alike enough that a retrieved keyframe already has
the arm in roughly the right pose. Measured on held-out transitions, not assumed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

BANK_FILE = "exemplars.safetensors"
INDEX_FILE = "exemplars.json"


class ExemplarBank:
    """Training (source frame, end keyframe) pairs grouped by subtask prompt."""

    def __init__(self, sources: np.ndarray, targets: np.ndarray, prompts: list[str],
                 episodes: np.ndarray | None = None, end_points: np.ndarray | None = None,
                 end_closed: np.ndarray | None = None) -> None:
        sources, targets = np.asarray(sources), np.asarray(targets)
        episodes = np.full(len(sources), -1) if episodes is None else np.asarray(episodes, dtype=np.int64)
        if sources.shape != targets.shape or sources.ndim != 4 or len({len(sources), len(prompts), len(episodes)}) > 1:
            raise ValueError(f"exemplar bank: sources {sources.shape}, targets {targets.shape}, "
                             f"{len(prompts)} prompts and {len(episodes)} episode indices do not match")
        if end_points is not None:
            end_points = np.asarray(end_points, dtype=np.float32)
            if end_points.shape != (len(sources), 2):
                raise ValueError(f"exemplar bank: end points {end_points.shape}, expected ({len(sources)}, 2)")
        self.sources, self.targets, self.prompts, self.episodes = sources, targets, list(prompts), episodes
        # each exemplar's cue end point (normalised image point where its gripper ends) and end gripper state
        # (its cue's colour): cue-aware retrieval
        self.end_points = end_points
        if end_closed is not None:
            end_closed = np.asarray(end_closed, dtype=bool)
            if end_closed.shape != (len(sources),):
                raise ValueError(f"exemplar bank: end states {end_closed.shape}, expected ({len(sources)},)")
        self.end_closed = end_closed
        self._by_prompt: dict[str, np.ndarray] = {}
        for prompt in dict.fromkeys(self.prompts):
            self._by_prompt[prompt] = np.flatnonzero(np.asarray(self.prompts) == prompt)
        self._flat = sources.reshape(len(sources), -1).astype(np.float32)

    def __len__(self) -> int:
        return len(self.sources)

    @property
    def known_prompts(self) -> list[str]:
        return list(self._by_prompt)

    @classmethod
    def from_transitions(cls, arrays: dict[str, np.ndarray], infos: list, split: str = "train") -> ExemplarBank:
        """The ``split`` transitions of a task's triplets (``keyframes.triplets.load_triplets``)."""
        from sweet_pipeline.keyframes.annotate import ends_closed

        keep = [k for k, info in enumerate(infos) if info.split == split]
        return cls(arrays["source_frames"][keep], arrays["target_frames"][keep], [infos[k].prompt for k in keep],
                   np.array([infos[k].episode_index for k in keep]),
                   np.array([infos[k].end_point for k in keep], dtype=np.float32).reshape(len(keep), 2),
                   np.array([ends_closed(infos[k].gripper_transition) for k in keep], dtype=bool))

    @classmethod
    def concatenate(cls, banks: list[ExemplarBank]) -> ExemplarBank:
        ends = None if any(b.end_points is None for b in banks) else np.concatenate([b.end_points for b in banks])
        states = None if any(b.end_closed is None for b in banks) else np.concatenate([b.end_closed for b in banks])
        return cls(np.concatenate([b.sources for b in banks]), np.concatenate([b.targets for b in banks]),
                   [p for b in banks for p in b.prompts], np.concatenate([b.episodes for b in banks]), ends, states)

    def nearest(self, images: np.ndarray, prompts: list[str],
                exclude_episodes: list[int | None] | None = None,
                cue_end_points: list[tuple[float, float] | None] | None = None, cue_radius: float = 0.0,
                cue_end_closed: list[bool | None] | None = None) -> np.ndarray:
        """The end keyframes of ``nearest_indices``' exemplars, (N, S, S, 3)."""
        return self.targets[self.nearest_indices(images, prompts, exclude_episodes, cue_end_points, cue_radius,
                                                 cue_end_closed)]

    def nearest_indices(self, images: np.ndarray, prompts: list[str],
                        exclude_episodes: list[int | None] | None = None,
                        cue_end_points: list[tuple[float, float] | None] | None = None, cue_radius: float = 0.0,
                        cue_end_closed: list[bool | None] | None = None) -> np.ndarray:
        """For each frame, the index of the same-prompt exemplar whose source is nearest (squared pixel
        distance). A prompt the bank has never seen is an error, not a silent guess.

        Cue-aware retrieval (``cue_radius`` > 0, normalised): for a frame with a cue end point, only the
        exemplars whose own end point lies within ``cue_radius`` of the closest one to the cue's end
        compete, so the retrieved arm ends where the cue points, and the nearest source frame among them
        wins (the scene most like this one). Frames without a cue use the frame alone. With
        ``cue_end_closed`` (the cue colour's end state) and a bank that knows its exemplars' end states, only
        exemplars ending in that state compete, when the prompt has any (a bank of demonstrations alone has
        one end state per subtask; counterfactual keyframes add the other).

        ``exclude_episodes[i]`` (an episode index, or None) leaves that episode's own exemplars out for
        frame i: editing a *training* transition must not retrieve its own end keyframe, or the
        "edit" is the truth (episode indices are per task; the prompt already names the task)."""
        images = np.asarray(images)
        if images.shape[1:] != self.sources.shape[1:]:
            raise ValueError(f"exemplar bank holds {self.sources.shape[1:]} frames; got {images.shape[1:]}")
        exclude_episodes = exclude_episodes or [None] * len(images)
        cue_end_points = cue_end_points if cue_radius > 0 and cue_end_points is not None else [None] * len(images)
        cue_end_closed = cue_end_closed if cue_radius > 0 and cue_end_closed is not None and \
            self.end_closed is not None else [None] * len(images)
        if cue_radius > 0 and self.end_points is None and any(c is not None for c in cue_end_points):
            raise ValueError("cue-aware retrieval needs the exemplars' end points; this bank was saved without them "
                             "(re-materialise planner_lora, or plan with cue_retrieval_radius 0)")
        out = []
        for image, prompt, excluded, cue_end, closed in zip(images, prompts, exclude_episodes, cue_end_points,
                                                           cue_end_closed):
            candidates = self._by_prompt.get(prompt)
            if candidates is None:
                raise ValueError(f"exemplar bank has no training transition with the prompt {prompt!r} (it knows "
                                 f"{self.known_prompts}); plan new text without retrieval (retrieval strength 0, "
                                 f"`sweet plan --retrieval-strength 0`)")
            if excluded is not None:
                candidates = candidates[self.episodes[candidates] != excluded]
                if not len(candidates):
                    raise ValueError(f"exemplar bank: no exemplar with the prompt {prompt!r} outside episode "
                                     f"{excluded}")
            if closed is not None and (self.end_closed[candidates] == closed).any():
                candidates = candidates[self.end_closed[candidates] == closed]
            if cue_end is not None:
                to_cue = np.linalg.norm(self.end_points[candidates] - np.asarray(cue_end, np.float32), axis=1)
                candidates = candidates[to_cue <= to_cue.min() + cue_radius]
            d = ((self._flat[candidates] - image.reshape(-1).astype(np.float32)) ** 2).sum(1)
            out.append(int(candidates[int(np.argmin(d))]))
        return np.array(out, dtype=np.int64)

    def save(self, directory: Path, strength: float, cue_radius: float = 0.0, keep_gripper_px: float = 0.0,
             keep_window_on: str = "cue") -> None:
        """Write the bank, the retrieval strength, the cue radius and the kept gripper window (side in px, and
        where it is centred) the planner was built with."""
        from safetensors.numpy import save_file

        directory = Path(directory)
        arrays = {"sources": np.ascontiguousarray(self.sources), "targets": np.ascontiguousarray(self.targets),
                  "episodes": np.ascontiguousarray(self.episodes)}
        if self.end_points is not None:
            arrays["end_points"] = np.ascontiguousarray(self.end_points)
        if self.end_closed is not None:
            arrays["end_closed"] = np.ascontiguousarray(self.end_closed.astype(np.uint8))
        save_file(arrays, str(directory / BANK_FILE))
        (directory / INDEX_FILE).write_text(json.dumps({"strength": strength, "cue_radius": cue_radius,
                                                        "keep_gripper_px": keep_gripper_px,
                                                        "keep_window_on": keep_window_on,
                                                        "prompts": self.prompts}, indent=1))

    @staticmethod
    def stored_kept_window(directory: Path) -> tuple[float, str]:
        """(side in px, centre) of the kept gripper window a bank was saved with; banks saved before either
        existed get what they had: no window (0), centred on the cue."""
        index = json.loads((Path(directory) / INDEX_FILE).read_text())
        return float(index.get("keep_gripper_px", 0.0)), str(index.get("keep_window_on", "cue"))

    @classmethod
    def load(cls, directory: Path) -> tuple[ExemplarBank, float, float]:
        """(bank, retrieval strength, cue radius) from a directory written by :meth:`save` (cue radius 0
        for banks saved before cue-aware retrieval existed: what they were built with)."""
        from safetensors.numpy import load_file

        directory = Path(directory)
        arrays = load_file(str(directory / BANK_FILE))
        index = json.loads((directory / INDEX_FILE).read_text())
        try:
            return (cls(arrays["sources"], arrays["targets"], index["prompts"], arrays.get("episodes"),
                        arrays.get("end_points"), arrays.get("end_closed")),
                    float(index["strength"]), float(index.get("cue_radius", 0.0)))
        except (KeyError, ValueError) as err:
            raise ValueError(f"{directory}: exemplar bank ({BANK_FILE}, {INDEX_FILE}) is malformed: {err}") from err

    @staticmethod
    def present(directory: Path) -> bool:
        return (Path(directory) / BANK_FILE).exists() and (Path(directory) / INDEX_FILE).exists()
