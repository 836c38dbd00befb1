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

    def __init__(self, sources: np.ndarray, targets: np.ndarray, prompts: list[str]) -> None:
        sources, targets = np.asarray(sources), np.asarray(targets)
        if sources.shape != targets.shape or sources.ndim != 4 or len(prompts) != len(sources):
            raise ValueError(f"exemplar bank: sources {sources.shape}, targets {targets.shape} and "
                             f"{len(prompts)} prompts do not match")
        self.sources, self.targets, self.prompts = sources, targets, list(prompts)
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
        keep = [k for k, info in enumerate(infos) if info.split == split]
        return cls(arrays["source_frames"][keep], arrays["target_frames"][keep], [infos[k].prompt for k in keep])

    @classmethod
    def concatenate(cls, banks: list[ExemplarBank]) -> ExemplarBank:
        return cls(np.concatenate([b.sources for b in banks]), np.concatenate([b.targets for b in banks]),
                   [p for b in banks for p in b.prompts])

    def nearest(self, images: np.ndarray, prompts: list[str]) -> np.ndarray:
        """For each frame, the end keyframe of the same-prompt exemplar whose source is nearest
        (squared pixel distance). A prompt the bank has never seen is an error, not a silent guess."""
        images = np.asarray(images)
        if images.shape[1:] != self.sources.shape[1:]:
            raise ValueError(f"exemplar bank holds {self.sources.shape[1:]} frames; got {images.shape[1:]}")
        out = []
        for image, prompt in zip(images, prompts):
            candidates = self._by_prompt.get(prompt)
            if candidates is None:
                raise KeyError(f"exemplar bank has no training transition with the prompt {prompt!r} (it knows "
                               f"{self.known_prompts}); plan without retrieval (retrieval strength 0) for new text")
            d = ((self._flat[candidates] - image.reshape(-1).astype(np.float32)) ** 2).sum(1)
            out.append(self.targets[candidates[int(np.argmin(d))]])
        return np.stack(out)

    def save(self, directory: Path, strength: float) -> None:
        """Write the bank and the retrieval strength the planner was built with."""
        from safetensors.numpy import save_file

        directory = Path(directory)
        save_file({"sources": np.ascontiguousarray(self.sources), "targets": np.ascontiguousarray(self.targets)},
                  str(directory / BANK_FILE))
        (directory / INDEX_FILE).write_text(json.dumps({"strength": strength, "prompts": self.prompts}, indent=1))

    @classmethod
    def load(cls, directory: Path) -> tuple[ExemplarBank, float]:
        """(bank, retrieval strength) from a directory written by :meth:`save`."""
        from safetensors.numpy import load_file

        directory = Path(directory)
        arrays = load_file(str(directory / BANK_FILE))
        index = json.loads((directory / INDEX_FILE).read_text())
        return cls(arrays["sources"], arrays["targets"], index["prompts"]), float(index["strength"])

    @staticmethod
    def present(directory: Path) -> bool:
        return (Path(directory) / BANK_FILE).exists() and (Path(directory) / INDEX_FILE).exists()
