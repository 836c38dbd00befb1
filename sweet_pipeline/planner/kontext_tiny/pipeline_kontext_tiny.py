"""kontext-tiny as a planner: weights (base + LoRA) in, edits out. Owns no training code."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from sweet_pipeline.keyframes.annotate import ends_closed
from sweet_pipeline.planner.base import ArrowCue, cue_frames
from sweet_pipeline.planner.exemplars import ExemplarBank
from sweet_pipeline.planner.kontext_tiny.configuration_kontext_tiny import KontextTinyConfig
from sweet_pipeline.planner.kontext_tiny.modeling_kontext_tiny import KontextTiny
from sweet_pipeline.planner.text_encoder import MiniLMTextEncoder
from sweet_pipeline.planner.training import from_model_space, to_model_space

BASE_WEIGHTS = "kontext_tiny.safetensors"
LORA_WEIGHTS = "kontext_tiny_lora.safetensors"
CHANGE_HEAD_WEIGHTS = "kontext_tiny_change_head.safetensors"  # with lora_trains_change_head
CONFIG = "config.json"
# where the kept window (keep_retrieved_gripper_px) sits: on the cue's end (measured, the default), or on the
# retrieved exemplar's own gripper (not yet measured through the graph: docs/BENCHMARKS.md, thirty-fourth session)
KEEP_WINDOW_CENTRES = ("cue", "retrieved")


def add_lora(model: KontextTiny) -> None:
    """peft LoRA on the DiT's attention and MLP projections; everything else frozen."""
    from peft import LoraConfig

    cfg = model.config
    for p in model.parameters():
        p.requires_grad_(False)
    model.transformer.add_adapter(LoraConfig(r=cfg.lora_rank, lora_alpha=cfg.lora_rank,
                                             target_modules=cfg.lora_targets, init_lora_weights="gaussian"))
    for name, p in model.named_parameters():
        p.requires_grad_("lora_" in name or (cfg.lora_trains_change_head and name.startswith("refine.")))


def save_base(model: KontextTiny, directory: Path) -> None:
    directory = Path(directory)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(directory / BASE_WEIGHTS))
    (directory / CONFIG).write_text(json.dumps(model.config.to_dict(), indent=1))


def load_base(directory: Path) -> KontextTiny:
    directory = Path(directory)
    model = KontextTiny(KontextTinyConfig(**json.loads((directory / CONFIG).read_text())))
    model.load_state_dict(load_file(str(directory / BASE_WEIGHTS)))
    return model.eval()


def save_lora(model: KontextTiny, directory: Path) -> None:
    from peft.utils import get_peft_model_state_dict

    state = get_peft_model_state_dict(model.transformer)
    save_file({k: v.contiguous() for k, v in state.items()}, str(Path(directory) / LORA_WEIGHTS))
    if model.config.lora_trains_change_head and model.refine is not None:
        save_file({k: v.contiguous() for k, v in model.refine.state_dict().items()},
                  str(Path(directory) / CHANGE_HEAD_WEIGHTS))
    (Path(directory) / CONFIG).write_text(json.dumps(model.config.to_dict(), indent=1))


def load_lora(model: KontextTiny, directory: Path) -> KontextTiny:
    """The LoRA's weights, its LoRA-time settings ``anchor_on_init`` and ``lora_trains_change_head`` (False
    for LoRAs saved before them) and, with the second, the change head it trained."""
    from peft.utils import set_peft_model_state_dict

    stored = json.loads((Path(directory) / CONFIG).read_text()) if (Path(directory) / CONFIG).exists() else {}
    model.config.anchor_on_init = bool(stored.get("anchor_on_init", False))
    model.config.lora_trains_change_head = bool(stored.get("lora_trains_change_head", False))
    add_lora(model)
    result = set_peft_model_state_dict(model.transformer, load_file(str(Path(directory) / LORA_WEIGHTS)))
    if getattr(result, "unexpected_keys", None):
        raise ValueError(f"{directory}: LoRA weights do not fit this model: {result.unexpected_keys[:3]}")
    if model.config.lora_trains_change_head and model.refine is not None:
        head = Path(directory) / CHANGE_HEAD_WEIGHTS
        if not head.exists():
            raise FileNotFoundError(f"{head}: missing; the LoRA's config.json says it trained the change head")
        model.refine.load_state_dict(load_file(str(head)))
    return model.eval()


class KontextTinyPlanner:
    """Edits with the kontext-tiny model. With an exemplar bank and ``retrieval_strength`` in (0, 1),
    each edit starts from the retrieved training keyframe noised to that strength (SDEdit) instead of
    from pure noise (``planner/exemplars.py`` says why); strength 0 means no retrieval. With
    ``cue_retrieval_radius`` > 0 (normalised), retrieval is cue-aware: the exemplar must end near the
    cue's end point (``ExemplarBank.nearest``), so the plan goes where the user's arrow points."""

    name = "kontext-tiny"

    def __init__(self, model: KontextTiny, text_encoder: MiniLMTextEncoder | None = None,
                 num_steps: int | None = None, batch_size: int = 16, exemplars: ExemplarBank | None = None,
                 retrieval_strength: float = 0.0, cue_retrieval_radius: float = 0.0,
                 keep_retrieved_gripper_px: float = 0.0, keep_window_on: str = "cue") -> None:
        if not 0.0 <= retrieval_strength < 1.0:
            raise ValueError(f"retrieval_strength must be in [0, 1) (0 = no retrieval), got {retrieval_strength}")
        if retrieval_strength and exemplars is None:
            raise ValueError("retrieval_strength > 0 needs an exemplar bank")
        self.model = model.eval()
        self.text_encoder = text_encoder or MiniLMTextEncoder(max_tokens=model.config.text_tokens)
        self.num_steps = num_steps or model.config.num_inference_steps
        self.batch_size = batch_size
        self.exemplars = exemplars
        self.retrieval_strength = retrieval_strength
        if cue_retrieval_radius < 0:
            raise ValueError(f"cue_retrieval_radius must be >= 0 (0 = retrieval by the frame only), got "
                             f"{cue_retrieval_radius}")
        if cue_retrieval_radius and (exemplars is None or exemplars.end_points is None):
            raise ValueError("cue-aware retrieval needs an exemplar bank with end points (re-materialise "
                             "planner_lora)")
        self.cue_retrieval_radius = cue_retrieval_radius
        if keep_retrieved_gripper_px < 0:
            raise ValueError(f"keep_retrieved_gripper_px must be >= 0 (0 = off), got {keep_retrieved_gripper_px}")
        # the retrieved keyframe shows the cue colour's gripper state where the edit tends to put the fingers
        # back (docs/BENCHMARKS.md, thirty-second session): keep its pixels in a window this wide (px) around
        # the cue's end point, feathered at the edge; 0 = the edit everywhere
        self.keep_retrieved_gripper_px = keep_retrieved_gripper_px
        if keep_window_on not in KEEP_WINDOW_CENTRES:
            raise ValueError(f"keep_window_on must be one of {KEEP_WINDOW_CENTRES}, got {keep_window_on!r}")
        self.keep_window_on = keep_window_on

    @classmethod
    def from_pretrained(cls, base_dir: Path, lora_dir: Path | None = None,
                        retrieval_strength: float | None = None, cue_retrieval_radius: float | None = None,
                        **kwargs) -> KontextTinyPlanner:
        """Base weights, optionally the LoRA, and the LoRA directory's exemplar bank when it has one
        (with the strength stored beside it unless ``retrieval_strength`` overrides it)."""
        model = load_base(base_dir)
        exemplars, stored_strength, stored_radius, stored_keep, stored_on = None, 0.0, 0.0, 0.0, "cue"
        if lora_dir is not None:
            load_lora(model, lora_dir)
            if ExemplarBank.present(lora_dir):
                exemplars, stored_strength, stored_radius = ExemplarBank.load(lora_dir)
                stored_keep, stored_on = ExemplarBank.stored_kept_window(lora_dir)
        strength = stored_strength if retrieval_strength is None else retrieval_strength
        radius = stored_radius if cue_retrieval_radius is None else cue_retrieval_radius
        kwargs.setdefault("keep_retrieved_gripper_px", stored_keep)
        kwargs.setdefault("keep_window_on", stored_on)
        return cls(model, exemplars=exemplars, retrieval_strength=strength, cue_retrieval_radius=radius, **kwargs)

    @property
    def image_size(self) -> int:
        """Side the editor works at; frames must be resized to it."""
        return self.model.config.image_size

    def _with(self, **changes) -> KontextTinyPlanner:
        """The same editor with some of its retrieval settings changed."""
        settings = dict(exemplars=self.exemplars, retrieval_strength=self.retrieval_strength,
                        cue_retrieval_radius=self.cue_retrieval_radius,
                        keep_retrieved_gripper_px=self.keep_retrieved_gripper_px, keep_window_on=self.keep_window_on)
        return KontextTinyPlanner(self.model, self.text_encoder, num_steps=self.num_steps, batch_size=self.batch_size,
                                  **{**settings, **changes})

    def without_retrieval(self) -> KontextTinyPlanner:
        """The same editor sampling every edit from pure noise (the paper's; the retrieval ablation)."""
        return self._with(exemplars=None, retrieval_strength=0.0, cue_retrieval_radius=0.0,
                          keep_retrieved_gripper_px=0.0)

    def with_cue_retrieval(self, radius: float, exemplars: ExemplarBank | None = None,
                           strength: float | None = None) -> KontextTinyPlanner:
        """The same editor with cue-aware retrieval at ``radius`` (normalised; 0 = by the frame only), over
        ``exemplars`` (default: its own bank), at retrieval ``strength`` (default: its own), e.g. to compare
        settings on one LoRA."""
        return self._with(exemplars=exemplars or self.exemplars, cue_retrieval_radius=radius,
                          retrieval_strength=self.retrieval_strength if strength is None else strength)

    def with_kept_gripper(self, side_px: float, on: str | None = None) -> KontextTinyPlanner:
        """The same planner keeping the retrieved keyframe in a ``side_px`` window (0 = off) centred ``on`` the
        retrieved exemplar's gripper or the cue's end (``KEEP_WINDOW_CENTRES``; default: its own)."""
        return self._with(keep_retrieved_gripper_px=side_px, keep_window_on=on or self.keep_window_on)

    def retrieve(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                 exclude_episodes: list[int | None] | None = None) -> np.ndarray:
        """The training keyframe each edit starts from: by the frame, and with cue-aware retrieval by each cue's
        end point and colour (``ExemplarBank.nearest``)."""
        return self.exemplars.targets[self.retrieve_indices(images, prompts, arrows, exclude_episodes)]

    def retrieve_indices(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                         exclude_episodes: list[int | None] | None = None) -> np.ndarray:
        """``retrieve``'s exemplars, as indices into the bank."""
        return self.exemplars.nearest_indices(images, prompts, exclude_episodes,
                                              cue_end_points=[None if a is None else a.end_point for a in arrows],
                                              cue_radius=self.cue_retrieval_radius,
                                              cue_end_closed=[None if a is None else ends_closed(a.gripper_transition)
                                                              for a in arrows])

    def kept_window_centres(self, arrows: list[ArrowCue | None], retrieved: np.ndarray) -> list:
        """Where the kept window sits for each edit (normalised (x, y); None = no window): on the retrieved
        exemplar's own gripper with ``keep_window_on="retrieved"`` where the bank knows its end point (an exemplar
        of the cue's colour may end several pixels from the cue: the other-state ones are drawn 6-28 px off the
        demonstrations' ends), else on the cue's end."""
        ends = self.exemplars.end_points if self.keep_window_on == "retrieved" else None
        return [None if a is None else (a.end_point if ends is None else tuple(float(v) for v in ends[k]))
                for a, k in zip(arrows, retrieved)]

    def edit_batch(self, images: np.ndarray, prompts: list[str], arrows: list[ArrowCue | None],
                   seed: int = 0, exclude_episodes: list[int | None] | None = None) -> np.ndarray:
        """``exclude_episodes``: per frame, a training episode whose exemplars retrieval must skip
        (editing that episode's own transitions; see ``ExemplarBank.nearest``)."""
        size = self.model.config.image_size
        images = np.asarray(images)
        if images.shape[1:] != (size, size, 3):
            raise ValueError(f"kontext-tiny was trained at {size} px; got frames of shape {images.shape[1:]}")
        conditions = cue_frames(images, arrows)
        chosen = self.retrieve_indices(images, prompts, arrows, exclude_episodes) if self.retrieval_strength else None
        retrieved = None if chosen is None else self.exemplars.targets[chosen]
        out = []
        for i in range(0, len(images), self.batch_size):
            sl = slice(i, i + self.batch_size)
            tokens, pooled = self.text_encoder(prompts[sl])
            init = to_model_space(retrieved[sl]) if retrieved is not None else None
            with torch.no_grad():
                x = self.model.sample(to_model_space(conditions[sl]), to_model_space(images[sl]), tokens, pooled,
                                      num_steps=self.num_steps, seed=seed + i, init=init,
                                      strength=self.retrieval_strength or 1.0)
            out.append(from_model_space(x))
        edits = np.concatenate(out)
        if retrieved is not None and self.keep_retrieved_gripper_px:
            edits = keep_window(edits, retrieved, self.kept_window_centres(arrows, chosen),
                                self.keep_retrieved_gripper_px)
        return edits


def keep_window(edits: np.ndarray, kept: np.ndarray, centres: list[tuple[float, float] | None],
                side_px: float) -> np.ndarray:
    """``edits`` (N, S, S, 3) uint8 with ``kept``'s pixels in a ``side_px`` square around each centre
    (normalised (x, y); None = leave that edit), blended linearly over its outer quarter."""
    size = edits.shape[1]
    ys, xs = np.mgrid[0:size, 0:size] + 0.5
    out = edits.copy()
    half = side_px / 2
    for i, centre in enumerate(centres):
        if centre is None:
            continue
        d = np.maximum(np.abs(xs - centre[0] * size), np.abs(ys - centre[1] * size))
        w = np.clip((half - d) / max(half / 4, 1e-6), 0.0, 1.0)[..., None]
        out[i] = np.round(w * kept[i] + (1 - w) * edits[i]).astype(np.uint8)
    return out
