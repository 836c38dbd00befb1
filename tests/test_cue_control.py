"""The controllability measure (issue #19): a planner that paints the gripper where the cue ends scores
~0 px and a shift response of 1; one that ignores the cue scores the displacement and 0."""

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from sweet_pipeline.evaluation.cue_control import (
    OTHER_END_STATE,
    controllability,
    displaced_cues,
    subtask_workspaces,
)
from sweet_pipeline.keyframes.annotate import ends_closed
from sweet_pipeline.planner.base import ArrowCue

SIZE = 64


def _dot(xy: tuple[float, float], closed: bool) -> np.ndarray:
    """A frame with one bright 'gripper' pixel block at xy (normalised); red channel = closed."""
    img = np.zeros((SIZE, SIZE, 3), np.uint8)
    x, y = (np.clip(np.asarray(xy), 0, 1) * (SIZE - 1)).round().astype(int)
    img[max(0, y - 1):y + 2, max(0, x - 1):x + 2] = (255 if closed else 0, 255, 255)
    return img


class BrightestPixelProbe(torch.nn.Module):
    """Reads the gripper as the brightest pixel's centre and 'closed' from its red channel."""

    def forward(self, images: torch.Tensor):
        b = images.shape[0]
        g = images[:, 1].reshape(b, -1)
        idx = g.argmax(1)
        ys, xs = idx // SIZE, idx % SIZE
        pts = torch.stack([(xs.float() + 0.5) / SIZE, (ys.float() + 0.5) / SIZE], -1)
        red = images[:, 0].reshape(b, -1).gather(1, idx[:, None]).squeeze(1)
        return torch.stack([pts, pts], 1), (red - 0.5) * 10


class CueFollower:
    name = "follower"

    def edit_batch(self, images, prompts, arrows, seed=0):
        return np.stack([_dot((0.5, 0.5) if a is None else a.end_point, ends_closed(a.gripper_transition)
                              if a else False) for a in arrows])


class CueIgnorer:
    name = "ignorer"

    def edit_batch(self, images, prompts, arrows, seed=0):
        return np.stack([_dot((0.5, 0.5), True) for _ in arrows])


@dataclass
class Info:
    step: int


class HeldOut:
    image_size = SIZE

    def __init__(self):
        self.cues = [ArrowCue((0.3, 0.3), (0.5, 0.5), "open->closed"), ArrowCue((0.5, 0.3), (0.5, 0.5), "open->closed")]
        self.infos = [Info(1), Info(1)]
        self.prompts = ["grasp", "grasp"]
        self.sources = np.stack([_dot((0.3, 0.3), False), _dot((0.5, 0.3), False)])
        self.targets = np.stack([_dot((0.5, 0.5), True)] * 2)
        self.nearest = self.targets.copy()

    def __len__(self):
        return 2

    def edits(self, planner, seed, with_cue=True):
        return planner.edit_batch(self.sources, self.prompts, self.cues if with_cue else [None, None], seed=seed)


def test_displaced_cues_stay_in_their_workspace():
    cue = ArrowCue((0.1, 0.1), (0.5, 0.5), "open->closed")
    box = (0.4, 0.4, 0.6, 0.6)
    moved = displaced_cues([cue], 100, [box], offsets_px=(5, 20), directions=4)
    assert {m.offset_px for m in moved} == {5.0}  # 20 px = 0.2 leaves the box in every direction
    assert len(moved) == 4 and all(0.4 <= m.cue.end_point[0] <= 0.6 for m in moved)
    assert all(m.cue.start_point == cue.start_point for m in moved)  # an arrow keeps its start
    circle = ArrowCue((0.5, 0.5), (0.5, 0.5), "closed->open", cue="circle")
    assert all(m.cue.start_point == m.cue.end_point for m in displaced_cues([circle], 100, [box], (5,), 4))
    assert OTHER_END_STATE["open->closed"] == "open->open" and ends_closed("closed->closed")


def test_a_cue_following_planner_scores_near_zero_and_an_ignoring_one_does_not():
    held = HeldOut()
    boxes = subtask_workspaces(held, [1, 1], np.array([[0.3, 0.3], [0.7, 0.7]]), margin=0.0)
    probe = BrightestPixelProbe()
    follow = controllability(held, CueFollower(), probe, boxes, offsets_px=(6, 12), directions=8)
    ignore = controllability(held, CueIgnorer(), probe, boxes, offsets_px=(6, 12), directions=8)
    assert follow["displaced_cues"] == ignore["displaced_cues"] > 0
    assert follow["cue_following_px"] < 1.5 and follow["shift_response"] == pytest.approx(1.0, abs=0.15)
    assert ignore["cue_following_px"] > 5 and abs(ignore["shift_response"]) < 0.05
    assert ignore["cue_following_px"] == pytest.approx(ignore["language_only_px"], abs=1.0)
    assert follow["colour_agreement_flipped"] == 1.0 and ignore["colour_agreement_flipped"] == 0.0
    assert follow["probe_agreement_on_true_keyframes"] == 1.0


class RetrievingFollower(CueFollower):
    """Retrieves, by the cue's end, from a bank whose exemplars' dots sit 6 px right of their recorded ends."""
    cue_retrieval_radius, retrieval_strength = 0.01, 0.3

    def __init__(self):
        from sweet_pipeline.planner.exemplars import ExemplarBank

        self.recorded = np.array([[x, y] for x in np.linspace(0.3, 0.7, 9) for y in np.linspace(0.3, 0.7, 9)],
                                 np.float32)
        drawn = [(x + 6 / SIZE, y) for x, y in self.recorded]
        self.exemplars = ExemplarBank(np.stack([_dot((0.3, 0.3), False)] * len(drawn)),
                                      np.stack([_dot(d, True) for d in drawn]), ["grasp"] * len(drawn),
                                      np.arange(len(drawn)), self.recorded)

    def retrieve_indices(self, images, prompts, arrows, exclude_episodes=None):
        return self.exemplars.nearest_indices(images, prompts, cue_end_points=[a.end_point for a in arrows],
                                              cue_radius=self.cue_retrieval_radius)

    def retrieve(self, images, prompts, arrows, exclude_episodes=None):
        return self.exemplars.targets[self.retrieve_indices(images, prompts, arrows)]


def test_the_retrieved_keyframes_distance_splits_into_the_banks_gap_and_the_probes_error():
    """The bank's share is measured against the exemplars' recorded ends, the probe's against its reading of
    the retrieved keyframe: here the recorded ends lie on a 3.2 px grid and every drawn gripper 6 px off its (the
    toy probe reads a 3 px dot by its top-left pixel, so to within 1.5 px)."""
    held = HeldOut()
    boxes = subtask_workspaces(held, [1, 1], np.array([[0.3, 0.3], [0.7, 0.7]]), margin=0.0)
    rows = controllability(held, RetrievingFollower(), BrightestPixelProbe(), boxes, offsets_px=(6, 12), directions=8)
    assert rows["probe_error_on_retrieved_px"] == pytest.approx(6.0, abs=1.5)
    assert 0.0 <= rows["cue_retrieved_recorded_end_px"] < 2.5  # the grid's nearest node, at most half a diagonal
    assert rows["cue_retrieved_keyframe_px"] > rows["cue_retrieved_recorded_end_px"]


def test_two_arrows_on_one_frame_move_a_cue_aware_retrieval_plan_their_way():
    """Cue-aware retrieval (the kontext-tiny planner's ``cue_retrieval_radius``): the same frame and text
    with the arrow pointing left or right retrieves exemplars whose gripper ends left or right."""
    from sweet_pipeline.planner.exemplars import ExemplarBank

    ends = np.array([[0.2, 0.5], [0.35, 0.5], [0.65, 0.5], [0.8, 0.5]], np.float32)
    targets = np.stack([_dot(tuple(e), True) for e in ends])
    sources = np.stack([_dot((0.5, 0.2), False)] * 4)
    bank = ExemplarBank(sources, targets, ["grasp"] * 4, np.arange(4), ends)
    frame = sources[:1]
    left = bank.nearest(frame, ["grasp"], cue_end_points=[(0.25, 0.5)], cue_radius=0.01)
    right = bank.nearest(frame, ["grasp"], cue_end_points=[(0.75, 0.5)], cue_radius=0.01)
    probe = BrightestPixelProbe()
    with torch.no_grad():
        x_left = probe(torch.from_numpy(left).permute(0, 3, 1, 2).float() / 255)[0][0, 0, 0]
        x_right = probe(torch.from_numpy(right).permute(0, 3, 1, 2).float() / 255)[0][0, 0, 0]
    assert x_right - x_left > 0.3


def _scene(objects: list[tuple[tuple[float, float], float]], size: int = 128) -> np.ndarray:
    """A flat grey table with a checkered 10 px object at each (xy normalised, opacity)."""
    img = np.full((size, size, 3), 120, np.uint8)
    pattern = np.kron((np.indices((5, 5)).sum(0) % 2), np.ones((2, 2)))  # 10 x 10 checkerboard
    patch = np.where(pattern[..., None] > 0, [200, 40, 40], [30, 30, 160]).astype(np.float32)
    for xy, alpha in objects:
        x, y = (np.asarray(xy) * (size - 1)).round().astype(int)
        region = img[y - 5:y + 5, x - 5:x + 5].astype(np.float32)
        img[y - 5:y + 5, x - 5:x + 5] = (alpha * patch + (1 - alpha) * region).round().astype(np.uint8)
    return img


def test_plan_object_presence_tells_once_from_duplicated_left_behind_and_elsewhere():
    from sweet_pipeline.evaluation.cue_control import plan_object_presence

    start, end = np.array([0.3, 0.5]), np.array([0.7, 0.4])
    first = _scene([(start, 1.0)])
    frames = np.stack([np.stack([first, _scene(objs)]) for objs in (
        [(end, 1.0)],  # moved: once
        [(start, 1.0), (end, 1.0)],  # left and copied: duplicated
        [(start, 0.35), (end, 1.0)],  # a faint ghost left at the start is still a duplicate
        [(start, 1.0)],  # never moved: left behind
        [],  # gone: elsewhere (the probe reads it at neither place)
    )])
    points = np.tile(np.stack([start, end])[None], (len(frames), 1, 1))
    read = points.copy()
    read[3, 1] = start  # the probe reads the object where it stayed
    read[4, 1] = [0.5, 0.95]
    out = plan_object_presence(frames, points, read, half_px=5)
    assert [r["presence"] for r in out["rows"]] == ["once", "duplicated", "duplicated", "left_behind", "elsewhere"]
    assert out["counts"] == {"once": 1, "duplicated": 2, "left_behind": 1, "elsewhere": 1}
    assert out["once_share"] == pytest.approx(0.2)
    # a keyframe where the object has not left its start patch is not counted
    near = np.tile(np.stack([start, start + [0.05, 0.0]])[None], (len(frames), 1, 1))
    assert plan_object_presence(frames, near, near, half_px=5)["keyframes"] == 0
