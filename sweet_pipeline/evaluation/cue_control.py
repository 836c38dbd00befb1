"""Does the cue steer the plan? Controllability of a planner on held-out transitions.

For each held-out transition the cue's end point is displaced to other reachable places (a ring of
offsets in pixels, several directions, kept inside the box where the training keyframes of the same
subtask end), the planner edits the source frame with each displaced cue, and the task-state probe
reads the gripper position from the edit. Rows:

- ``cue following``: distance from the displaced end point to the gripper read from the edit (the bar
  in issue #19: at most 6 px at 128 px);
- ``language only``: the same distance for the planner's edit without any cue, and ``nearest training
  keyframe``: for the retrieved keyframe; both ignore the cue by construction, so they are the
  do-nothing baselines a cue-following planner has to beat;
- ``shift response``: the gripper's displacement between the displaced-cue edit and the true-cue edit,
  projected on the cue's displacement, divided by its length (1 = the plan moves with the cue, 0 =
  it ignores it);
- ``colour``: the cue drawn with the other gripper colour (open <-> closed at the end), and whether the
  probe's open/closed reading of the edit matches the colour. The probe's own agreement on the true
  keyframes is reported beside it, since a probe that cannot read the gripper makes the row meaningless;
  for a planner that retrieves by the cue, the same agreement of the keyframe it retrieves for the other
  colour, before the edit, says whether a miss is the bank's or the edit's.

All distances are in pixels of the held-out frames' side. The probe's own gripper error on real frames
(its ``heldout_real_frames.json``) is the resolution of every distance here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sweet_pipeline.evaluation.probe import TaskStateProbe, read_task_state
from sweet_pipeline.keyframes.annotate import ends_closed
from sweet_pipeline.planner.base import ArrowCue

# the other gripper colour: same start state, the other end state
OTHER_END_STATE = {"open->closed": "open->open", "open->open": "open->closed",
                   "closed->closed": "closed->open", "closed->open": "closed->closed"}


@dataclass(frozen=True)
class DisplacedCue:
    transition: int  # index into the held-out set
    offset_px: float
    direction: float  # radians, image axes (x right, y down)
    cue: ArrowCue


def workspace_box(points: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1), normalised: the box the given gripper points span, grown by ``margin``."""
    points = np.asarray(points, float).reshape(-1, 2)
    if not len(points):
        raise ValueError("workspace_box: no points")
    lo, hi = points.min(0) - margin, points.max(0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def displaced_cues(cues: list[ArrowCue], image_size: int, workspaces: list[tuple[float, float, float, float]],
                   offsets_px: tuple[float, ...] = (8, 16, 24), directions: int = 8) -> list[DisplacedCue]:
    """Every cue's end point moved by each offset in each of ``directions`` directions, where the moved
    end stays inside that cue's workspace box (``workspaces[i]``, e.g. where the training keyframes of
    the same subtask end); in-place cues (circles) are moved as a whole."""
    out = []
    for i, cue in enumerate(cues):
        x0, y0, x1, y1 = workspaces[i]
        for r in offsets_px:
            for k in range(directions):
                theta = 2 * np.pi * k / directions
                d = np.array([np.cos(theta), np.sin(theta)]) * r / image_size
                end = np.asarray(cue.end_point, float) + d
                if not (x0 <= end[0] <= x1 and y0 <= end[1] <= y1):
                    continue
                start = np.asarray(cue.start_point, float) + (d if cue.cue == "circle" else 0.0)
                out.append(DisplacedCue(i, float(r), float(theta),
                                        replace(cue, start_point=tuple(start), end_point=tuple(end))))
    return out


def _gripper_px(probe: TaskStateProbe, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    read = read_task_state(probe, images)
    return read["points"][:, 0] * images.shape[1], read["closed"].astype(bool)


def subtask_workspaces(held_out, train_steps: list[int], train_end_points: np.ndarray,
                       margin: float) -> list[tuple[float, float, float, float]]:
    """Per held-out transition: the box where the training keyframes of the same subtask (step) end,
    grown by ``margin`` (normalised): the reachable places a displaced cue may point to."""
    train_steps, train_end_points = np.asarray(train_steps), np.asarray(train_end_points, float)
    boxes = {s: workspace_box(train_end_points[train_steps == s], margin) for s in set(train_steps.tolist())}
    missing = sorted({i.step for i in held_out.infos} - set(boxes))
    if missing:
        raise ValueError(f"no training keyframe of subtask step(s) {missing}: no workspace to displace cues in")
    return [boxes[i.step] for i in held_out.infos]


def task_controllability(held_out, planner, probe: TaskStateProbe, seed: int = 0,
                         offsets_px: tuple[float, ...] = (8, 16, 24), directions: int = 8, margin_px: float = 4.0,
                         examples: int = 0) -> dict:
    """``controllability`` of one task: the workspaces from its training transitions
    (``held_out.train_infos``), offsets and margin given in pixels at 128 px and scaled to the held-out
    frames' side. What the ``cue_controllability`` asset and ``benchmarks.cue_control`` both run."""
    train = held_out.train_infos
    scale = held_out.image_size / 128
    boxes = subtask_workspaces(held_out, [i.step for i in train], np.array([i.end_point for i in train]),
                               margin_px * scale / held_out.image_size)
    return controllability(held_out, planner, probe, boxes, seed=seed, offsets_px=tuple(o * scale for o in offsets_px),
                           directions=directions, examples=examples)


def controllability(held_out, planner, probe: TaskStateProbe, workspaces: list[tuple[float, float, float, float]],
                    seed: int = 0, offsets_px: tuple[float, ...] = (8, 16, 24), directions: int = 8,
                    examples: int = 0) -> dict:
    """The controllability rows of one task's held-out set (``keyframe_eval.HeldOutSet``) for ``planner``;
    ``workspaces``: one box per held-out transition (``subtask_workspaces``). ``examples`` > 0 adds a
    picture under ``"strip"`` (not JSON): rows of (frame with the displaced cue and a cross at its end,
    the cue-retrieved keyframe when the planner retrieves by the cue, the edit, the language-only edit)."""
    size = held_out.image_size
    n = len(held_out)
    moved = displaced_cues(held_out.cues, size, workspaces, offsets_px, directions)
    if not moved:
        raise ValueError("no displaced cue stays inside the workspace; widen it or use smaller offsets")
    idx = np.array([m.transition for m in moved])
    targets = np.array([m.cue.end_point for m in moved]) * size  # (M, 2) px
    true_ends = np.array([c.end_point for c in held_out.cues]) * size
    displacement = targets - true_ends[idx]

    with_true_cue = held_out.edits(planner, seed)
    language_only = held_out.edits(planner, seed, with_cue=False)
    displaced = planner.edit_batch(held_out.sources[idx], [held_out.prompts[i] for i in idx], [m.cue for m in moved],
                                   seed=seed)
    flipped_cues = [replace(c, gripper_transition=OTHER_END_STATE[c.gripper_transition]) for c in held_out.cues]
    flipped = planner.edit_batch(held_out.sources, held_out.prompts, flipped_cues, seed=seed)

    grip_true_cue, closed_true_cue = _gripper_px(probe, with_true_cue)
    grip_moved, _ = _gripper_px(probe, displaced)
    grip_language, _ = _gripper_px(probe, language_only)
    grip_nearest, _ = _gripper_px(probe, held_out.nearest)
    _, closed_flipped = _gripper_px(probe, flipped)
    _, closed_truth_read = _gripper_px(probe, held_out.targets)

    def dist(points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points - targets, axis=-1)

    # a planner that retrieves by the cue: how far its retrieved keyframe alone (before the edit) is
    retrieved_px, retrieved, closed_retrieved_flipped = None, None, None
    bank_gap_px, probe_on_retrieved_px = None, None
    radius = getattr(planner, "cue_retrieval_radius", 0.0)
    if radius and getattr(planner, "retrieval_strength", 0.0):
        chosen = planner.retrieve_indices(held_out.sources[idx], [held_out.prompts[i] for i in idx],
                                          [m.cue for m in moved])
        retrieved = planner.exemplars.targets[chosen]
        grip_retrieved = _gripper_px(probe, retrieved)[0]
        retrieved_px = float(dist(grip_retrieved).mean())
        ends = planner.exemplars.end_points
        if ends is not None:
            # split the retrieved keyframe's distance into the bank's share (the cue's end to where the chosen
            # exemplar's gripper really ended, from the simulator) and the probe's (its reading of that keyframe
            # against the same recorded end): the probe's share is the resolution of every row here
            recorded = ends[chosen].astype(float) * size
            bank_gap_px = float(dist(recorded).mean())
            probe_on_retrieved_px = float(np.linalg.norm(grip_retrieved - recorded, axis=-1).mean())
        # the other colour: does the retrieved keyframe alone show it (the bank), before the edit (the LoRA)?
        _, closed_retrieved_flipped = _gripper_px(probe, planner.retrieve(held_out.sources, held_out.prompts,
                                                                          flipped_cues))

    shift = grip_moved - grip_true_cue[idx]
    response = (shift * displacement).sum(-1) / np.maximum((displacement ** 2).sum(-1), 1e-9)
    by_offset = {}
    for r in offsets_px:
        sel = np.array([m.offset_px == r for m in moved])
        if sel.any():
            by_offset[f"{r:g}"] = {"cues": int(sel.sum()), "cue_following_px": float(dist(grip_moved)[sel].mean()),
                                   "language_only_px": float(dist(grip_language[idx])[sel].mean()),
                                   "nearest_px": float(dist(grip_nearest[idx])[sel].mean()),
                                   "shift_response": float(response[sel].mean())}
    wanted_closed = np.array([ends_closed(c.gripper_transition) for c in flipped_cues])
    true_closed = np.array([ends_closed(c.gripper_transition) for c in held_out.cues])
    out = {
        "transitions": n, "displaced_cues": len(moved), "offsets_px": list(offsets_px), "directions": directions,
        "cue_following_px": float(dist(grip_moved).mean()),
        "cue_following_median_px": float(np.median(dist(grip_moved))),
        "language_only_px": float(dist(grip_language[idx]).mean()),
        "nearest_px": float(dist(grip_nearest[idx]).mean()),
        "cue_retrieved_keyframe_px": retrieved_px,
        "cue_retrieved_recorded_end_px": bank_gap_px,
        "probe_error_on_retrieved_px": probe_on_retrieved_px,
        "shift_response": float(response.mean()),
        "true_cue_gripper_px": float(np.linalg.norm(grip_true_cue - true_ends, axis=-1).mean()),
        "colour_agreement_flipped": float((closed_flipped == wanted_closed).mean()),
        "colour_agreement_flipped_retrieved_keyframe": None if closed_retrieved_flipped is None else
        float((closed_retrieved_flipped == wanted_closed).mean()),
        "colour_agreement_true_cue": float((closed_true_cue == true_closed).mean()),
        "probe_agreement_on_true_keyframes": float((closed_truth_read == true_closed).mean()),
        "by_offset_px": by_offset,
    }
    if examples:
        out["strip"] = _example_strip(held_out, moved, idx, targets, displaced, language_only, retrieved, examples)
    return out


def _example_strip(held_out, moved, idx, targets, displaced, language_only, retrieved, rows: int) -> np.ndarray:
    import cv2

    from sweet_pipeline.keyframes.arrows import keyframe_strip
    from sweet_pipeline.planner.base import cue_frames

    # the largest displacements show most; one per transition
    order = sorted(range(len(moved)), key=lambda k: -moved[k].offset_px)
    picked, seen = [], set()
    for k in order:
        if moved[k].transition not in seen:
            seen.add(moved[k].transition)
            picked.append(k)
        if len(picked) == rows:
            break
    lines = []
    for k in picked:
        frame = cue_frames(held_out.sources[idx[k]][None], [moved[k].cue])[0]
        tiles = [frame] + ([retrieved[k]] if retrieved is not None else []) + [displaced[k], language_only[idx[k]]]
        tiles = [np.ascontiguousarray(t.copy()) for t in tiles]
        for t in tiles:  # the displaced end point, on every tile
            cv2.drawMarker(t, tuple(int(v) for v in targets[k]), (255, 0, 255), cv2.MARKER_CROSS, 7, 1)
        labels = ["cue moved"] + (["retrieved"] if retrieved is not None else []) + ["edit", "no cue"]
        lines.append(keyframe_strip(tiles, labels))
    return np.concatenate(lines)


# --- duplicated objects in plans ---------------------------------------------------------------------------
PRESENCE_CLASSES = ("once", "duplicated", "left_behind", "elsewhere")


def object_match_at(image: np.ndarray, first_frame: np.ndarray, xy: np.ndarray, half: int, slack: int) -> float:
    """Best normalised cross-correlation (OpenCV TM_CCOEFF_NORMED) of the first frame's object patch (half side
    ``half`` px around ``xy``, normalised) within ``slack`` px of the same place in ``image``. It ignores
    brightness and contrast, so a faint ghost of the object still scores high; NaN for a flat patch."""
    size = first_frame.shape[0]
    cx, cy = (np.clip(np.asarray(xy, float), 0, 1) * (size - 1)).round().astype(int)

    def crop(img: np.ndarray, h: int) -> np.ndarray:
        return img[max(0, cy - h):cy + h + 1, max(0, cx - h):cx + h + 1]

    template, region = crop(first_frame, half), crop(image, half + slack)
    if template.std() < 1e-3 or region.shape[0] < template.shape[0] or region.shape[1] < template.shape[1]:
        return float("nan")
    import cv2

    return float(cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED).max())


def plan_object_presence(frames: np.ndarray, object_points: np.ndarray, read_points: np.ndarray, half_px: int,
                         slack_px: int = 3, match_min: float = 0.5) -> dict:
    """Does the moved object appear once in each planned keyframe (issue #19's duplicated-object bar)?

    ``frames`` (E, M+1, H, W, 3): keyframes k_0..k_M of E episodes, k_0 the true first frame (a plan, or the
    true keyframes as a check of the measure); ``object_points`` (E, M+1, 2): the object's true image position
    (normalised) at each true keyframe; ``read_points`` (E, M+1, 2): where the task-state probe reads the
    object in ``frames``. A keyframe counts where the object has left its start patch (moved more than
    2 ``half_px`` + ``slack_px`` px). There:

    - left at the start: the first frame's object patch is still found where the object started
      (``object_match_at`` >= ``match_min``, the edit filter's object-match floor);
    - where it went: the probe reads the object nearer its true end position than its start.

    Both is a duplicate (the object stays put while a copy rides in the arm), only the second ``once``.
    The end is read by the probe and not by template matching: the carried object is occluded by the
    fingers and its template scores 0.2-0.5 on the true keyframes themselves."""
    frames, points, read = np.asarray(frames), np.asarray(object_points, float), np.asarray(read_points, float)
    size = frames.shape[2]
    rows = []
    for e in range(len(frames)):
        for m in range(1, frames.shape[1]):
            moved_px = float(np.linalg.norm(points[e, m] - points[e, 0]) * size)
            if moved_px <= 2 * half_px + slack_px:
                continue
            match = object_match_at(frames[e, m], frames[e, 0], points[e, 0], half_px, slack_px)
            left = bool(match >= match_min)
            went = bool(np.linalg.norm(read[e, m] - points[e, m]) < np.linalg.norm(read[e, m] - points[e, 0]))
            kind = ("duplicated" if went else "left_behind") if left else ("once" if went else "elsewhere")
            rows.append({"episode": e, "keyframe": m, "moved_px": round(moved_px, 1),
                         "start_match": None if np.isnan(match) else round(match, 3), "presence": kind})
    counts = {k: sum(r["presence"] == k for r in rows) for k in PRESENCE_CLASSES}
    n = len(rows)
    return {"keyframes": n, "counts": counts, "once_share": counts["once"] / n if n else None,
            "duplicated_share": counts["duplicated"] / n if n else None, "half_px": half_px,
            "slack_px": slack_px, "match_min": match_min, "rows": rows}


def held_out_plan_presence(episodes: list, annotations: list, plans: np.ndarray, plan_episodes: list[int],
                           camera_matrix: np.ndarray, image_size: int, probe: TaskStateProbe, split: str = "heldout",
                           half_fraction: float = 0.04) -> dict:
    """``plan_object_presence`` of the successive plans (``plans``: one row per entry of ``plan_episodes``,
    the episode index of each) of the ``split`` episodes (simulated, with images), with object patches of half
    side ``half_fraction`` of the image side (the edit filter's object patch). ``true_keyframes`` is the same
    measure on the episodes' true keyframes: what a plan that gets the object right scores."""
    from sweet_pipeline.evaluation.probe import probe_labels

    by_index = {e.meta["episode_index"]: e for e in episodes}
    row_of = {ep: r for r, ep in enumerate(plan_episodes)}
    chosen = [a for a in annotations if by_index[a.episode_index].meta["split"] == split]
    missing = sorted(a.episode_index for a in chosen if a.episode_index not in row_of)
    if missing:
        raise ValueError(f"no plan for {split} episode(s) {missing[:5]}: re-materialise edited_targets")
    if not chosen:
        raise ValueError(f"no {split} episode to measure plans on")
    truths = np.stack([by_index[a.episode_index].images[a.keyframe_indices] for a in chosen])
    points = np.stack([probe_labels(by_index[a.episode_index], camera_matrix, image_size)["points"]
                       [a.keyframe_indices, 1] for a in chosen])
    planned = plans[[row_of[a.episode_index] for a in chosen]].copy()
    planned[:, 0] = truths[:, 0]  # a plan's k_0 is the episode's first frame

    def presence(frames: np.ndarray) -> dict:
        read = read_task_state(probe, frames.reshape(-1, *frames.shape[2:]))["points"][:, 1]
        out = plan_object_presence(frames, points, read.reshape(*frames.shape[:2], 2),
                                   max(2, int(round(half_fraction * image_size))))
        for r in out["rows"]:
            r["episode"] = chosen[r["episode"]].episode_index
        return out

    return {"split": split, "episodes": len(chosen), **presence(planned), "true_keyframes": presence(truths)}
