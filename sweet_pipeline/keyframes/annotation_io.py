"""Annotation files: our JSON schema (validated on load) and the authors' release format.

Our schema (``sweet-annotations/1``, documented in docs/ANNOTATIONS.md)::

    {"schema": "sweet-annotations/1", "task": "lift",
     "episodes": [{"episode_index": 0, "seed": 3, "num_frames": 120, "source": "phases",
                   "transitions": [{"step": 1, "start_frame": 0, "end_frame": 41,
                                    "text": "...", "prompt": "...",
                                    "gripper_transition": "open->closed", "cue": "arrow",
                                    "start_point": [0.51, 0.22], "end_point": [0.50, 0.47]}]}]}

The authors' release annotates, per transition, a start and end frame index and a prompt. Their
exact file layout was not available to us; :func:`load_release_annotations` accepts a JSON object
mapping an episode name (``demo_N`` or an index) to a list of transitions, or a list of
``{"episode": ..., "transitions": [...]}`` records, with the keys spelled ``start``/``start_frame``/
``start_idx``, ``end``/``end_frame``/``end_idx`` and ``prompt``/``text``/``instruction``. Cues and
gripper classes are then computed from the episode data.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from sweet_pipeline.errors import InputError, reading
from sweet_pipeline.keyframes.annotate import GRIPPER_TRANSITIONS, EpisodeAnnotation, Transition

SCHEMA_ID = "sweet-annotations/1"


class AnnotationError(InputError):
    """Invalid annotation; names the file, the episode and the field."""

    def __init__(self, path: str | Path, episode: object, field_name: str, problem: str) -> None:
        super().__init__(path, problem, episode, field_name)


def _require(cond: bool, path, episode, field_name, problem) -> None:
    if not cond:
        raise AnnotationError(path, episode, field_name, problem)


def validate_transitions(path, episode, spans: list[tuple[int, int, str]], num_frames: int | None) -> None:
    """Monotonic indices, inside the episode, non-empty text."""
    previous_end = -1
    for i, (start, end, text) in enumerate(spans):
        where = f"transitions[{i}]"
        _require(_is_int(start) and _is_int(end), path, episode, f"{where}.start_frame",
                 f"frame indices must be integers, got {start!r}, {end!r}")
        _require(start >= 0, path, episode, f"{where}.start_frame", f"negative index {start}")
        _require(end > start, path, episode, f"{where}.end_frame", f"end {end} not after start {start}")
        _require(start >= previous_end, path, episode, f"{where}.start_frame",
                 f"start {start} before the previous transition's end {previous_end} (indices must be monotonic)")
        if num_frames is not None:
            _require(end < num_frames, path, episode, f"{where}.end_frame",
                     f"index {end} outside the episode ({num_frames} frames)")
        _require(isinstance(text, str) and text.strip() != "", path, episode, f"{where}.text", "empty text")
        previous_end = end


def save_annotations(path: Path, task: str, annotations: list[EpisodeAnnotation]) -> None:
    payload = {"schema": SCHEMA_ID, "task": task, "episodes": [a.to_json() for a in annotations]}
    tmp = Path(f"{path}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=1))
    tmp.replace(path)


def load_annotations(path: Path, num_frames: dict[int, int] | None = None) -> tuple[str, list[EpisodeAnnotation]]:
    """Load and validate a ``sweet-annotations/1`` file; ``num_frames`` (episode -> length) adds the
    check that indices lie inside the episodes."""
    path = Path(path)
    with reading(path, "annotation file"):
        text = path.read_text()
    try:
        payload = json.loads(text)
    except json.JSONDecodeError as exc:
        raise AnnotationError(path, "-", "<file>", f"not valid JSON: {exc}") from exc
    _require(isinstance(payload, dict) and payload.get("schema") == SCHEMA_ID, path, "-", "schema",
             f"expected {SCHEMA_ID!r}")
    _require(isinstance(payload.get("task"), str), path, "-", "task", "missing task name")
    _require(isinstance(payload.get("episodes"), list), path, "-", "episodes", "missing list of episodes")
    out = []
    for i, ep in enumerate(payload["episodes"]):
        _require(isinstance(ep, dict), path, f"#{i}", "episodes", f"expected an object, got {type(ep).__name__}")
        for key in ("episode_index", "num_frames", "transitions"):
            _require(key in ep, path, ep.get("episode_index", f"#{i}"), key, "missing")
        idx = ep["episode_index"]
        _require(isinstance(ep["transitions"], list), path, idx, "transitions", "expected a list")
        _require(_is_int(ep["num_frames"]) and ep["num_frames"] > 0, path, idx, "num_frames",
                 "must be a positive integer")
        _require(_is_int(ep.get("seed", -1)), path, idx, "seed", "must be an integer")
        _require(isinstance(idx, int) and not isinstance(idx, bool) and idx >= 0, path, idx, "episode_index",
                 "must be a non-negative integer")
        _require(idx not in {a.episode_index for a in out}, path, idx, "episode_index", "episode annotated twice")
        transitions = []
        for j, tr in enumerate(ep["transitions"]):
            where = f"transitions[{j}]"
            _require(isinstance(tr, dict), path, idx, where, f"expected an object, got {type(tr).__name__}")
            for key in TRANSITION_FIELDS:
                _require(key in tr, path, idx, f"{where}.{key}", "missing")
            unknown = sorted(set(tr) - set(TRANSITION_FIELDS))
            _require(not unknown, path, idx, f"{where}.{unknown[0] if unknown else ''}",
                     f"unknown field (known: {', '.join(TRANSITION_FIELDS)})")
            _require(_is_int(tr["step"]) and tr["step"] >= 1, path, idx, f"{where}.step", "must be an integer >= 1")
            for key in ("text", "prompt"):
                _require(isinstance(tr[key], str), path, idx, f"{where}.{key}", "must be a string")
            _require(tr["gripper_transition"] in GRIPPER_TRANSITIONS, path, idx,
                     f"transitions[{j}].gripper_transition", f"must be one of {GRIPPER_TRANSITIONS}")
            _require(tr["cue"] in ("arrow", "circle"), path, idx, f"transitions[{j}].cue", "must be arrow or circle")
            for key in ("start_point", "end_point"):
                pt = tr[key]
                _require(isinstance(pt, list | tuple) and len(pt) == 2 and all(_is_number(v) for v in pt), path,
                         idx, f"transitions[{j}].{key}", "must be [x, y] (finite numbers)")
            transitions.append(Transition.from_json(tr))
        limit = num_frames.get(idx) if num_frames else ep["num_frames"]
        validate_transitions(path, idx, [(t.start_frame, t.end_frame, t.text) for t in transitions], limit)
        out.append(EpisodeAnnotation(task=payload["task"], episode_index=idx, seed=ep.get("seed", -1),
                                     num_frames=ep["num_frames"], transitions=transitions,
                                     source=ep.get("source", str(path))))
    return payload["task"], out


TRANSITION_FIELDS = ("step", "start_frame", "end_frame", "text", "prompt", "gripper_transition", "cue",
                     "start_point", "end_point")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    import math

    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


_KEYS = {
    "start": ("start_frame", "start", "start_idx", "start_index"),
    "end": ("end_frame", "end", "end_idx", "end_index"),
    "prompt": ("prompt", "text", "instruction"),
}


def _pick(record: dict, kind: str, path, episode, j):
    for key in _KEYS[kind]:
        if key in record:
            return record[key]
    raise AnnotationError(path, episode, f"transitions[{j}].{_KEYS[kind][0]}",
                          f"missing (accepted spellings: {', '.join(_KEYS[kind])})")


def _episode_number(name) -> int:
    """An episode index from an integer or a name ``N``, ``demo_N`` or ``episode_N``; anything else
    (``1.0``, ``demo_1_b``, ``true``) is refused rather than guessed."""
    if isinstance(name, bool):
        raise ValueError(name)
    if isinstance(name, int):
        if name < 0:
            raise ValueError(name)
        return name
    m = re.fullmatch(r"(?:demo_|episode_)?(\d+)", str(name))
    if not m:
        raise ValueError(name)
    return int(m.group(1))


def _no_duplicate_keys(pairs: list[tuple[str, object]]) -> dict:
    seen: dict = {}
    for key, value in pairs:
        if key in seen:
            raise ValueError(f"key {key!r} appears twice")
        seen[key] = value
    return seen


def load_release_annotations(
    path: Path, num_frames: dict[int, int] | None = None
) -> dict[int, list[tuple[int, int, str]]]:
    """Read the authors' release-style file: episode -> [(start, end, prompt), ...], validated and kept
    exactly: an episode named twice, a name that is not an episode number, or transitions that do not
    chain (each starting where the previous ended, the keyframe chain the plan is made of) are refused."""
    path = Path(path)
    with reading(path, "JSON annotation file"):
        text = path.read_text()
    try:
        payload = json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except json.JSONDecodeError as exc:
        raise AnnotationError(path, "-", "<file>", f"not valid JSON: {exc}") from exc
    except ValueError as exc:  # a duplicate key: json would silently keep the last
        raise AnnotationError(path, "-", "<file>", f"{exc} (each episode once)") from exc
    if isinstance(payload, dict):
        items = list(payload.items())
    elif isinstance(payload, list):
        items = []
        for i, rec in enumerate(payload):
            _require(isinstance(rec, dict) and "transitions" in rec, path, f"#{i}", "transitions", "missing")
            items.append((rec.get("episode", rec.get("demo", i)), rec["transitions"]))
    else:
        raise AnnotationError(path, "-", "<file>", "expected a JSON object or list")
    out: dict[int, list[tuple[int, int, str]]] = {}
    names: dict[int, object] = {}
    for name, records in items:
        try:
            ep = _episode_number(name)
        except ValueError as exc:
            raise AnnotationError(path, name, "episode", "not an episode number (an integer, or demo_N / "
                                  "episode_N)") from exc
        if ep in out:
            raise AnnotationError(path, name, "episode", f"episode {ep} is annotated twice (also as {names[ep]!r})")
        _require(isinstance(records, list) and records, path, name, "transitions", "expected a non-empty list")
        for j, r in enumerate(records):
            _require(isinstance(r, dict), path, name, f"transitions[{j}]", "expected an object with start, end and "
                     f"prompt, got {type(r).__name__}")
        spans = [tuple(_pick(r, kind, path, name, j) for kind in ("start", "end", "prompt"))
                 for j, r in enumerate(records)]
        validate_transitions(path, name, spans, (num_frames or {}).get(ep))
        for j in range(1, len(spans)):
            _require(spans[j][0] == spans[j - 1][1], path, name, f"transitions[{j}].start_frame",
                     f"starts at {spans[j][0]}, the previous transition ends at {spans[j - 1][1]}: a plan is a "
                     "chain of keyframes, so each subtask must start where the previous one ended")
        out[ep], names[ep] = spans, name
    return out


def _point(record: dict, path, episode, where: str) -> tuple[float, float] | None:
    """An arrow end point in image pixels: ``x``/``y``, or ``point``/``pixel`` as [x, y]; None when absent."""
    if "x" in record or "y" in record:
        value = [record.get("x"), record.get("y")]
    else:
        value = record.get("point", record.get("pixel"))
    if value is None:
        return None
    _require(isinstance(value, list) and len(value) == 2 and all(_is_number(v) and v >= 0 for v in value),
             path, episode, where, f"expected pixel coordinates [x, y] >= 0, got {value!r}")
    return float(value[0]), float(value[1])


def load_release_layout(prompts_path: Path, meta_dir: Path, num_frames: dict[int, int] | None = None) -> dict:
    """The authors' release layout: a prompt list (records with ``step_name``, ``task``, ``demo_name``,
    ``step_idx``, ``prompt``) and, per step, a meta file ``<meta_dir>/<step_name>.json`` with ``video_id``,
    ``step_name``, ``A.frame_index`` (start) and ``B.frame_index`` (end), and arrow end points in image
    pixels where the annotator gave them (``A.x``/``A.y`` or ``A.point``).

    Returns {episode: [(start, end, prompt, start_px | None, end_px | None), ...]} in step order, each
    episode's steps numbered 1..M without gaps and chained (each starting where the previous ended)."""
    prompts_path, meta_dir = Path(prompts_path), Path(meta_dir)
    with reading(prompts_path, "JSON prompt list"):
        payload = json.loads(prompts_path.read_text(), object_pairs_hook=_no_duplicate_keys)
    _require(isinstance(payload, list) and payload, prompts_path, "-", "<file>", "expected a non-empty JSON list of "
             "step records (step_name, task, demo_name, step_idx, prompt)")
    steps: dict[int, dict[int, tuple]] = {}
    for i, rec in enumerate(payload):
        _require(isinstance(rec, dict), prompts_path, f"#{i}", "record", "expected an object")
        for key in ("step_name", "demo_name", "step_idx", "prompt"):
            _require(key in rec, prompts_path, rec.get("demo_name", f"#{i}"), key, "missing")
        try:
            ep = _episode_number(rec["demo_name"])
        except ValueError as exc:
            raise AnnotationError(prompts_path, rec["demo_name"], "demo_name", "not an episode name (demo_N, "
                                  "episode_N or an integer)") from exc
        step = rec["step_idx"]
        _require(_is_int(step) and step >= 1, prompts_path, ep, "step_idx", f"expected an integer >= 1, got {step!r}")
        _require(step not in steps.get(ep, {}), prompts_path, ep, "step_idx", f"step {step} listed twice")
        meta_path = meta_dir / f"{rec['step_name']}.json"
        _require(meta_path.exists(), meta_path, ep, "step_name", f"no meta file for step {rec['step_name']!r}")
        with reading(meta_path, "JSON step meta file", episode=ep):
            meta = json.loads(meta_path.read_text(), object_pairs_hook=_no_duplicate_keys)
        _require(isinstance(meta, dict), meta_path, ep, "<file>", "expected a JSON object")
        _require(meta.get("step_name", rec["step_name"]) == rec["step_name"], meta_path, ep, "step_name",
                 f"{meta.get('step_name')!r} does not match the prompt list's {rec['step_name']!r}")
        if "video_id" in meta:
            try:
                same = _episode_number(meta["video_id"]) == ep
            except ValueError:
                same = False
            _require(same, meta_path, ep, "video_id", f"{meta['video_id']!r} is not episode {rec['demo_name']!r}")
        ends = []
        for key in ("A", "B"):
            _require(isinstance(meta.get(key), dict) and "frame_index" in meta[key], meta_path, ep,
                     f"{key}.frame_index", "missing")
            ends.append((meta[key]["frame_index"], _point(meta[key], meta_path, ep, f"{key}.point")))
        steps.setdefault(ep, {})[step] = (ends[0][0], ends[1][0], rec["prompt"], ends[0][1], ends[1][1])
    out = {}
    for ep, by_step in sorted(steps.items()):
        numbers = sorted(by_step)
        _require(numbers == list(range(1, len(numbers) + 1)), prompts_path, ep, "step_idx",
                 f"steps {numbers}: expected 1..{len(numbers)} without gaps")
        rows = [by_step[k] for k in numbers]
        validate_transitions(meta_dir, ep, [r[:3] for r in rows], (num_frames or {}).get(ep))
        for j in range(1, len(rows)):
            _require(rows[j][0] == rows[j - 1][1], meta_dir, ep, f"step {j + 1} A.frame_index",
                     f"starts at {rows[j][0]}, step {j} ends at {rows[j - 1][1]}: each subtask must start where "
                     "the previous one ended")
        out[ep] = rows
    return out
