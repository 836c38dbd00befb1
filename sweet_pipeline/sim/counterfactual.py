"""Counterfactual keyframe transitions: the same source keyframe, the gripper sent somewhere else.

In a demonstration the end of a subtask is almost determined by the scene and the text (the cube is
where it is), so an editor trained on demonstrations alone learns to ignore the cue: a user's arrow to
another place gets the same plan (issue #19). Here, for a training transition, the simulator is
restored to the source keyframe's state and the arm is driven to the true end point displaced by a
random image offset (and, for some samples, with the other gripper state at the end); the frame it
reaches is rendered. The cue drawn for such a sample ends where the arm really ended, so the cue is the
only source of where the gripper goes, and its colour of what the gripper does.

Driving uses the scripted experts' control law (OSC_POSE deltas toward a position, the orientation of
the true end keyframe). A long carry goes up first, across, then down, as the experts' do: driven
straight, a carried can caught on its bin's wall and the arm stayed up to 57 cm short. The end gripper
state is then commanded, whether the arm got there or stalled against something, and held for a few steps
so the fingers settle: switched only on arrival, 14 of 24 Can frames showed the other state from the one
their cue's colour and label said (docs/BENCHMARKS.md). Whatever the arm does on the way (nudge the
object, close on air) is physics, and the frame shows it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from sweet_pipeline.data.schema import Episode, finger_opening
from sweet_pipeline.keyframes.annotate import CIRCLE_THRESHOLD, EpisodeAnnotation, Transition, gripper_transition
from sweet_pipeline.keyframes.arrows import draw_cue
from sweet_pipeline.keyframes.triplets import COUNTERFACTUAL_SPLIT, TripletInfo
from sweet_pipeline.sim.env import SimEnv, project_points
from sweet_pipeline.sim.experts import POS_SCALE, PhaseExpert, _quat_to_mat, limit_speed, rotation_action


@dataclass
class CounterfactualConfig:
    per_transition: int = 1  # counterfactual samples drawn from each training transition
    min_offset_px: float = 6.0  # image displacement of the end point, pixels at 128 px
    max_offset_px: float = 28.0
    # the displaced end (and the point the arm reached) stays this far inside the frame, pixels at 128 px: a
    # gripper at or past the edge is cut off, and the probe read such Square frames 10-20 px off and learned
    # nothing from them (13 of Can's 208 ends and 7 of Square's were outside the frame, docs/BENCHMARKS.md)
    border_px: float = 6.0
    offset_draws: int = 16  # (radius, direction) draws to find a displaced end inside the frame
    flip_fraction: float = 0.25  # samples whose end gripper state is the other one (the cue's colour)
    max_steps: int = 160  # control steps to reach the displaced point (a Can demo carries ~80 cm in 67-82)
    # a carry (gripper closed at the start) longer than lift_min_m across goes via this far above its higher end:
    # the Can expert carries 0.20 m above the place target to clear the bins' walls; 0.05 still caught on them
    lift_above_m: float = 0.15
    lift_min_m: float = 0.08
    stall_steps: int = 12  # the arm has stalled when its error shrank less than stall_m over this many steps
    stall_m: float = 0.002
    # steps holding the end gripper state before the frame is taken: robosuite's fingers take ~13 steps to open;
    # at 8 the probe read 2 of 16 Can grippers opened mid-carry as open, at 16 6 of 23 (docs/BENCHMARKS.md)
    settle_steps: int = 16
    tolerance_m: float = 0.006
    min_height_m: float = 0.01  # above the true end's height minus this: do not push into the table
    max_samples: int = 0  # > 0: a random subset of that many (transition, sample) jobs; 0 = all
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.min_offset_px <= self.max_offset_px:
            raise ValueError(f"offsets must satisfy 0 < min_offset_px <= max_offset_px, got "
                             f"{self.min_offset_px}, {self.max_offset_px}")
        if not 0.0 <= self.flip_fraction <= 1.0:
            raise ValueError(f"flip_fraction must be in [0, 1], got {self.flip_fraction}")
        if self.border_px < 0 or self.offset_draws < 1:
            raise ValueError(f"border_px must be >= 0 and offset_draws >= 1, got {self.border_px}, "
                             f"{self.offset_draws}")
        if self.per_transition < 0:
            raise ValueError(f"per_transition must be >= 0, got {self.per_transition}")
        if self.max_samples < 0:
            raise ValueError(f"max_samples must be >= 0 (0 = all), got {self.max_samples}")


def image_jacobian(point: np.ndarray, camera_matrix: np.ndarray, image_size: int, eps: float = 1e-3) -> np.ndarray:
    """(2, 2): pixels per metre of the image point of ``point`` under world x and y moves."""
    base = project_points(point[None], camera_matrix, image_size)[0]
    cols = []
    for axis in (0, 1):
        moved = point.copy()
        moved[axis] += eps
        cols.append((project_points(moved[None], camera_matrix, image_size)[0] - base) / eps)
    return np.stack(cols, axis=1)


def displaced_world_target(end_pos: np.ndarray, offset_px: np.ndarray, camera_matrix: np.ndarray,
                           image_size: int, iterations: int = 4) -> np.ndarray:
    """A world point at the true end's height whose image point is ``offset_px`` away (Newton steps on
    the camera projection: perspective makes one linear step land ~10 % short)."""
    end_pos = np.asarray(end_pos, float)
    wanted = project_points(end_pos[None], camera_matrix, image_size)[0] + np.asarray(offset_px, float)
    goal = end_pos.copy()
    for _ in range(iterations):
        residual = wanted - project_points(goal[None], camera_matrix, image_size)[0]
        goal[:2] += np.linalg.solve(image_jacobian(goal, camera_matrix, image_size), residual)
    return goal


def inside_frame(point_px: np.ndarray, image_size: int, border_px: float) -> bool:
    """Whether an image point (pixels) lies at least ``border_px`` inside an ``image_size`` frame."""
    point_px = np.asarray(point_px, float)
    return bool(np.all(point_px >= border_px) and np.all(point_px <= image_size - border_px))


def draw_offset(rng: np.random.Generator, end_px: np.ndarray, image_size: int, cfg: CounterfactualConfig
                ) -> np.ndarray | None:
    """An image offset (pixels at ``image_size``) of ``cfg.min_offset_px``-``cfg.max_offset_px`` (at 128 px) in
    a random direction that keeps ``end_px`` + offset ``cfg.border_px`` inside the frame; None when
    ``cfg.offset_draws`` draws found none (an end in a corner)."""
    scale = image_size / 128
    for _ in range(cfg.offset_draws):
        radius = rng.uniform(cfg.min_offset_px, cfg.max_offset_px) * scale
        theta = rng.uniform(0, 2 * np.pi)
        offset = radius * np.array([np.cos(theta), np.sin(theta)])
        if inside_frame(np.asarray(end_px, float) + offset, image_size, cfg.border_px * scale):
            return offset
    return None


def route(start: np.ndarray, target: np.ndarray, carrying: bool, cfg: CounterfactualConfig) -> list[np.ndarray]:
    """Waypoints from ``start`` to ``target``: straight, or for a long carry up, across and down."""
    start, target = np.asarray(start, float), np.asarray(target, float)
    if not carrying or np.linalg.norm(target[:2] - start[:2]) < cfg.lift_min_m:
        return [target]
    high = max(start[2], target[2]) + cfg.lift_above_m
    return [np.array([start[0], start[1], high]), np.array([target[0], target[1], high]), target]


def drive_to(sim: SimEnv, target: np.ndarray, target_quat: np.ndarray, grip_start: float, grip_end: float,
             cfg: CounterfactualConfig) -> dict:
    """From the current sim state, move the eef to ``target`` with the orientation ``target_quat`` (xyzw),
    holding ``grip_start``, via ``route``'s waypoints, until it is there, stalls or runs out of
    ``max_steps``; then command ``grip_end`` and hold it for ``settle_steps`` while still servoing to the
    target. Returns the final obs."""
    target_rot = _quat_to_mat(target_quat)
    obs = sim.observation()

    def step(goal: np.ndarray, grip: float) -> float:
        nonlocal obs
        err = goal - np.asarray(obs["robot0_eef_pos"])
        delta = limit_speed(err / POS_SCALE * PhaseExpert.gain, PhaseExpert.max_speed)
        rot = rotation_action(target_rot, obs["robot0_eef_quat"])
        obs = sim.step(np.concatenate([np.clip(delta, -1, 1), rot, [grip]]))
        return float(np.linalg.norm(goal - np.asarray(obs["robot0_eef_pos"])))

    waypoints = route(np.asarray(obs["robot0_eef_pos"], float), np.asarray(target, float), grip_start > 0, cfg)
    budget = cfg.max_steps
    for k, goal in enumerate(waypoints):
        last = k == len(waypoints) - 1
        reach = max(cfg.tolerance_m, 0.015) if last else 0.02
        history: list[float] = []
        while budget > 0:
            budget -= 1
            history.append(step(goal, grip_start))
            if history[-1] < reach:
                break
            if len(history) > cfg.stall_steps and history[-1 - cfg.stall_steps] - history[-1] < cfg.stall_m:
                break  # stalled: blocked by the scene, or a waypoint it cannot reach
    for _ in range(cfg.settle_steps):
        step(np.asarray(target, float), grip_end)
    return obs


def training_transitions(episodes: list[Episode],
                         annotations: list[EpisodeAnnotation]) -> list[tuple[Episode, Transition]]:
    """(episode, transition) for every transition of every training episode, in episode order: what
    counterfactual samples are drawn from."""
    by_index = {a.episode_index: a for a in annotations}
    return [(e, tr) for e in episodes if e.meta.get("split", "train") == "train"
            for tr in by_index[e.meta["episode_index"]].transitions]


def counterfactual_triplets(sim: SimEnv, episodes: list[Episode], annotations: list[EpisodeAnnotation],
                            camera_matrix: np.ndarray, cfg: CounterfactualConfig, progress: bool = True,
                            log=None) -> tuple[dict[str, np.ndarray], list[TripletInfo]]:
    """Counterfactual samples of every training episode's transitions, as planner triplets
    (``keyframes.triplets``: cue frame, plain source, target, infos with split ``"counterfactual"``);
    the end point and gripper transition in each info are the ones the arm reached. Two more arrays hold
    the task state each target frame shows, from the simulator, in ``evaluation.probe.probe_labels``'
    convention, so the task-state probe can also learn arms off the demonstrations' paths:
    ``target_points`` (n, 2, 2) gripper and object image points (normalised), ``target_closed`` (n,)
    the commanded end gripper state (what the cue's colour says). ``target_finger_opening`` (n,) is the
    finger opening (m) the frame shows, from the simulator, so whether each frame shows the state its
    label says can be counted (``label_agreement``)."""
    rng = np.random.default_rng(cfg.seed)
    size = sim.image_size
    border = cfg.border_px * size / 128
    jobs = [job for job in training_transitions(episodes, annotations) for _ in range(cfg.per_transition)]
    if cfg.max_samples and len(jobs) > cfg.max_samples:  # in episode order, so each episode resets once
        jobs = [jobs[k] for k in np.sort(rng.choice(len(jobs), cfg.max_samples, replace=False))]
    arrow, plain, target, points, closed, opening, infos = [], [], [], [], [], [], []
    object_key = sim.spec.object_obs[0]
    reset_for = None
    dropped = 0
    for n, (episode, tr) in enumerate(tqdm(jobs, desc=f"{sim.spec.name}: counterfactual keyframes",
                                           disable=not progress)):
        states = episode.require("sim_states", "counterfactual keyframes")
        if reset_for is not episode:
            # a reset toggles robosuite's visualisation sites off, as for the demonstrations' own frames
            # (restoring a state does not touch them; without it a green gripper-site line is drawn)
            sim.reset(episode.seed)
            reset_for = episode
        command = episode.gripper_command
        start_closed, end_closed = command[tr.start_frame] > 0, command[tr.end_frame] > 0
        if rng.random() < cfg.flip_fraction:
            end_closed = not end_closed
        end_pos = np.asarray(episode.eef_pos[tr.end_frame], float)
        offset = draw_offset(rng, project_points(end_pos[None], camera_matrix, size)[0], size, cfg)
        if offset is None:
            dropped += 1
            continue
        goal = displaced_world_target(end_pos, offset, camera_matrix, size)
        goal[2] = max(goal[2], end_pos[2] - cfg.min_height_m)
        sim.set_flat_state(states[tr.start_frame])
        obs = drive_to(sim, goal, np.asarray(episode.eef_quat[tr.end_frame], float), 1.0 if start_closed else -1.0,
                       1.0 if end_closed else -1.0, cfg)
        reached = np.asarray(obs["robot0_eef_pos"], float)
        end_point = project_points(reached[None], camera_matrix, size)[0] / size
        if not inside_frame(end_point * size, size, border):  # stalled near the edge: no gripper to see
            dropped += 1
            continue
        frame = sim.render()
        start_point = np.asarray(tr.start_point, float)
        cue = "circle" if np.linalg.norm(end_point - start_point) < CIRCLE_THRESHOLD else "arrow"
        colour = gripper_transition(bool(start_closed), bool(end_closed))
        source = episode.images[tr.start_frame]
        plain.append(source)
        arrow.append(draw_cue(source, tuple(start_point), tuple(end_point), colour, cue))
        target.append(frame)
        object_pos = np.asarray(obs[object_key], float)
        points.append(project_points(np.stack([reached, object_pos]), camera_matrix, size) / size)
        closed.append(float(end_closed))
        opening.append(float(finger_opening(np.asarray(obs["robot0_gripper_qpos"], float))))
        infos.append(TripletInfo(int(episode.meta["episode_index"]), int(episode.seed), tr.step, tr.start_frame, -1,
                                 tr.prompt, colour, cue, (float(start_point[0]), float(start_point[1])),
                                 (float(end_point[0]), float(end_point[1])), COUNTERFACTUAL_SPLIT))
        if log and (n + 1) % 50 == 0:
            log(f"{sim.spec.name}: {n + 1}/{len(jobs)} counterfactual keyframes")
    if dropped and log:
        log(f"{sim.spec.name}: {dropped} of {len(jobs)} counterfactual samples dropped: their gripper would end "
            f"within {cfg.border_px:g} px (at 128 px) of the frame's edge")
    if not infos:
        raise ValueError(f"{sim.spec.name}: no training transitions to draw counterfactual keyframes from"
                         + (f" ({dropped} samples ended at the frame's edge)" if dropped else ""))
    return {"arrow_frames": np.stack(arrow), "source_frames": np.stack(plain), "target_frames": np.stack(target),
            "target_points": np.stack(points).astype(np.float32), "target_closed": np.array(closed, np.float32),
            "target_finger_opening": np.array(opening, np.float32)}, infos


def label_agreement(arrays: dict[str, np.ndarray], closed_width: float) -> dict | None:
    """How many counterfactual frames show the gripper state their label (and cue colour) says: the finger
    opening below ``closed_width`` against ``target_closed``. None for exemplars written before the opening
    was recorded."""
    if "target_finger_opening" not in arrays:
        return None
    shows_closed = arrays["target_finger_opening"] < closed_width
    labelled_closed = arrays["target_closed"] > 0.5
    return {"frames": int(len(shows_closed)), "showing_their_label": int(np.sum(shows_closed == labelled_closed)),
            "labelled_closed_showing_open": int(np.sum(labelled_closed & ~shows_closed)),
            "labelled_open_showing_closed": int(np.sum(~labelled_closed & shows_closed))}
