"""Quality filter over planner edits, in the paper's four terms, each a measured test against the
ground-truth keyframe of the transition:

- background distortion: PSNR of the edit outside the region the robot and object occupy (the
  pixels that change between the source frame and the true target, dilated), must be >= a floor;
- object disappearance: the object's patch in the source frame (around its projected position) must
  be found again in the edit near the object's true target position (best normalised
  cross-correlation, OpenCV template matching, >= a floor); a vanished or smeared object fails;
- robot inconsistency: inside the robot/object region (outside the object window) the edit must be
  clearly closer to the true target than the unedited source frame is: MSE(edit) / MSE(source) <= a
  ratio (and MSE(edit) <= an absolute ceiling, off by default). An arm left where it was, or smeared
  over the scene, fails here. The ratio adapts to how far the robot moves in a subtask: with one
  absolute ceiling the long reach of Lift's first subtask (copying the source scores ~0.1) failed
  every edit, so Gen and Mix had no edited goal for that subtask at all (docs/BENCHMARKS.md);
- wrong task state: the task-state probe's gripper and object positions read from the edit must lie
  within a pixel radius of the truth, and its gripper open/closed reading must agree.

Thresholds live in configuration (``FilterThresholds``), and every score is kept, so a threshold can
be re-chosen without re-running the planner.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from sweet_pipeline.settings import check_settings, setting

if TYPE_CHECKING:
    from sweet_pipeline.evaluation.probe import TaskStateProbe

TESTS = ("background_distortion", "object_disappearance", "robot_inconsistency", "wrong_task_state")


@dataclass(frozen=True)
class FilterThresholds:
    """The filter's thresholds and region geometry. The pipeline's ``[<profile>.edit_filter]`` section."""

    background_psnr_min: float = setting(24.0, "background distortion: PSNR (dB) floor outside the robot/object "
                                         "region", ge=0)
    object_match_min: float = setting(0.5, "object disappearance: floor of the best normalised cross-correlation "
                                      "(TM_CCOEFF_NORMED) of the source's object patch near its true target "
                                      "position", ge=-1, le=1)
    robot_region_ratio_max: float = setting(0.8, "robot inconsistency: MSE(edit) / MSE(unedited source) ceiling "
                                            "inside the robot/object region (the edit must move the robot "
                                            "clearly closer)", gt=0)
    # copying the source scores ~0.1 on Lift, so an absolute ceiling fails every long reach
    robot_region_mse_max: float = setting(1.0, "robot inconsistency: absolute MSE ceiling ([0,1] pixels) inside "
                                          "the robot/object region; 1.0 = off", gt=0)
    gripper_px_max: float = setting(0.1, "wrong task state: probe gripper-position error ceiling, fraction of the "
                                    "image side", gt=0)
    # wide: the Lift probe's own object error on real frames is ~0.07-0.2
    object_px_max: float = setting(0.2, "wrong task state: probe object-position error ceiling, fraction of the "
                                   "image side", gt=0)
    require_gripper_state: bool = setting(True, "wrong task state: the probe's open/closed reading of the edit "
                                          "must agree with the truth")
    change_threshold: float = setting(0.08, "|source - target| in [0,1] that marks a pixel as robot/object "
                                      "motion (the region mask)", gt=0, le=1)
    dilate_fraction: float = setting(0.04, "dilation of that mask, fraction of the image side", ge=0, le=1)
    object_window_fraction: float = setting(0.08, "half side of the object window, fraction of the image side",
                                            gt=0, le=1)
    object_patch_fraction: float = setting(0.04, "half side of the object template, fraction of the image side",
                                           gt=0, le=1)

    def __post_init__(self) -> None:
        check_settings(self)


def _region_masks(source: np.ndarray, target: np.ndarray, object_xy: np.ndarray, th: FilterThresholds):
    size = source.shape[0]
    change = (np.abs(source.astype(np.float32) - target.astype(np.float32)).max(-1) / 255.0) > th.change_threshold
    k = max(1, int(round(th.dilate_fraction * size)))
    moving = cv2.dilate(change.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
    window = np.zeros((size, size), bool)
    r = max(1, int(round(th.object_window_fraction * size)))
    cx, cy = (np.clip(object_xy, 0, 1) * size).astype(int)
    window[max(0, cy - r):cy + r + 1, max(0, cx - r):cx + r + 1] = True
    return moving, window


def _mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    if not mask.any():
        return 0.0
    d = (a.astype(np.float32) - b.astype(np.float32)) / 255.0
    return float((d[mask] ** 2).mean())


def _object_match(edit: np.ndarray, source: np.ndarray, source_xy: np.ndarray, target_xy: np.ndarray,
                  th: FilterThresholds) -> float:
    size = source.shape[0]
    r, w = max(2, int(round(th.object_patch_fraction * size))), max(3, int(round(th.object_window_fraction * size)))

    def crop(img, xy, half):
        cx, cy = (np.clip(xy, 0, 1) * (size - 1)).astype(int)
        return img[max(0, cy - half):cy + half + 1, max(0, cx - half):cx + half + 1]

    template, region = crop(source, source_xy, r), crop(edit, target_xy, w + r)
    if template.shape[0] > region.shape[0] or template.shape[1] > region.shape[1] or template.std() < 1e-3:
        return 0.0
    return float(cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED).max())


def score_edits(edits: np.ndarray, sources: np.ndarray, targets: np.ndarray, true_points: np.ndarray,
                true_closed: np.ndarray, probe: TaskStateProbe, source_points: np.ndarray,
                th: FilterThresholds | None = None) -> list[dict[str, float]]:
    """Per-edit scores of the four tests. ``true_points`` (N, 2, 2): normalised gripper and object
    image positions at the target keyframe; ``true_closed`` (N,) 0/1; ``source_points`` the same
    positions at the source frame."""
    # imported here: FilterThresholds is the pipeline's configuration section, loaded without torch
    from sweet_pipeline.evaluation.probe import read_task_state

    th = th or FilterThresholds()
    read = read_task_state(probe, edits)
    rows = []
    for i, (edit, src, tgt) in enumerate(zip(edits, sources, targets)):
        moving, window = _region_masks(src, tgt, true_points[i, 1], th)
        background = ~moving & ~window
        bg_mse = _mse(edit, tgt, background)
        robot = moving & ~window
        robot_mse = _mse(edit, tgt, robot)
        err = np.linalg.norm(read["points"][i] - true_points[i], axis=-1)
        rows.append({
            "background_psnr": float(10 * np.log10(1.0 / max(bg_mse, 1e-10))),
            "object_match": _object_match(edit, src, source_points[i, 1], true_points[i, 1], th),
            "robot_region_mse": robot_mse,
            "robot_region_ratio": robot_mse / max(_mse(src, tgt, robot), 1e-8),
            "gripper_error": float(err[0]),
            "object_error": float(err[1]),
            "gripper_state_agrees": bool(read["closed"][i] == (true_closed[i] > 0.5)),
        })
    return rows


def apply_thresholds(scores: list[dict], th: FilterThresholds) -> list[dict[str, bool]]:
    """Which tests each edit *fails* (True = failed); an edit passes when it fails none."""
    out = []
    for s in scores:
        out.append({
            "background_distortion": s["background_psnr"] < th.background_psnr_min,
            "object_disappearance": s["object_match"] < th.object_match_min,
            "robot_inconsistency": (s["robot_region_mse"] > th.robot_region_mse_max
                                    or s["robot_region_ratio"] > th.robot_region_ratio_max),
            "wrong_task_state": (s["gripper_error"] > th.gripper_px_max or s["object_error"] > th.object_px_max
                                 or (th.require_gripper_state and not s["gripper_state_agrees"])),
        })
    return out


def filter_summary(failures: list[dict[str, bool]]) -> dict:
    passed = sum(not any(f.values()) for f in failures)
    return {"edits": len(failures), "passed": passed,
            "pass_rate": passed / len(failures) if failures else 0.0,
            "failed": {t: int(sum(f[t] for f in failures)) for t in TESTS}}


EDITED_GOAL_SOURCES = ("single_step", "plan")  # where an edited goal can come from


def candidate_edits(edits: dict[str, np.ndarray], plan_episodes: list[int], infos, triplets: list[int],
                    source: str) -> np.ndarray:
    """The candidate goal of each triplet from one source: its single-step edit (with cue) or the
    keyframe at the triplet's step in its episode's successive plan (``plan_episodes``: the episode of
    each row of ``edits["plans"]``)."""
    if source == "single_step":
        return edits["single_step_with_arrow"][triplets]
    if source == "plan":
        row = {e: r for r, e in enumerate(plan_episodes)}
        missing = sorted({infos[k].episode_index for k in triplets} - set(row))
        if missing:
            raise ValueError(f"edited_targets edits.json field 'plans' has no plan for episode(s) {missing[:5]}: "
                             "re-materialise edited_targets for this task")
        return np.stack([edits["plans"][row[infos[k].episode_index], infos[k].step] for k in triplets])
    raise ValueError(f"unknown edited-goal source {source!r}; known: {', '.join(EDITED_GOAL_SOURCES)}")
