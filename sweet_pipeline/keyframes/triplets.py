"""Planner training triplets: (arrow frame, subtask prompt, target keyframe), plus the plain source
frame for arrow dropout. Stored as one safetensors file of uint8 image stacks plus a JSON index."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sweet_pipeline.data.schema import Episode
from sweet_pipeline.keyframes.annotate import EpisodeAnnotation
from sweet_pipeline.keyframes.arrows import draw_transition

TRIPLETS_FILE = "triplets.safetensors"
INDEX_FILE = "triplets.json"


# the split of counterfactual keyframe transitions (sim.counterfactual): rendered, not demonstrated
COUNTERFACTUAL_SPLIT = "counterfactual"


@dataclass
class TripletInfo:
    episode_index: int
    seed: int
    step: int
    start_frame: int
    end_frame: int
    prompt: str
    gripper_transition: str
    cue: str
    start_point: tuple[float, float]
    end_point: tuple[float, float]
    split: str = "train"  # "heldout" triplets come from held-out seeds: evaluation only


def build_triplets(
    episodes: list[Episode], annotations: list[EpisodeAnnotation]
) -> tuple[dict[str, np.ndarray], list[TripletInfo]]:
    arrow, plain, target, infos = [], [], [], []
    by_index = {a.episode_index: a for a in annotations}
    for i, episode in enumerate(episodes):
        ann = by_index[episode.meta.get("episode_index", i)]
        for tr in ann.transitions:
            source = episode.images[tr.start_frame]
            plain.append(source)
            arrow.append(draw_transition(source, tr))
            target.append(episode.images[tr.end_frame])
            infos.append(TripletInfo(ann.episode_index, ann.seed, tr.step, tr.start_frame, tr.end_frame, tr.prompt,
                                     tr.gripper_transition, tr.cue, tr.start_point, tr.end_point,
                                     episode.meta.get("split", "train")))
    arrays = {
        "arrow_frames": np.stack(arrow),
        "source_frames": np.stack(plain),
        "target_frames": np.stack(target),
    }
    return arrays, infos


def save_triplets(directory: Path, arrays: dict[str, np.ndarray], infos: list[TripletInfo]) -> None:
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(Path(directory) / TRIPLETS_FILE))
    (Path(directory) / INDEX_FILE).write_text(json.dumps([asdict(i) for i in infos], indent=1))


def load_triplets(directory: Path) -> tuple[dict[str, np.ndarray], list[TripletInfo]]:
    from safetensors.numpy import load_file

    arrays = load_file(str(Path(directory) / TRIPLETS_FILE))
    infos = [TripletInfo(**{**d, "start_point": tuple(d["start_point"]), "end_point": tuple(d["end_point"])})
             for d in json.loads((Path(directory) / INDEX_FILE).read_text())]
    return arrays, infos
