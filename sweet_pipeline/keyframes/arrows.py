"""The spatial cue drawn on a source keyframe (OpenCV): a semi-transparent arrow from the gripper's
image position at k_m towards its position at k_{m+1}, or a circle for an in-place action; colour
encodes the gripper transition. Deterministic: same inputs, same pixels."""

from __future__ import annotations

import cv2
import numpy as np

# RGB, as the release's rule prompt describes them
CUE_COLOURS: dict[str, tuple[int, int, int]] = {
    "open->closed": (0, 255, 0),  # green
    "closed->closed": (0, 0, 255),  # blue
    "closed->open": (255, 255, 0),  # yellow
    "open->open": (255, 0, 0),  # red
}
CUE_ALPHA = 0.7  # opacity of the marker over the frame

RULE_PROMPT = (
    "Follow the semi-transparent motion marker. An arrow shows the gripper's movement direction, a circle "
    "an in-place action. Colour gives the gripper-state transition: green open to closed, blue closed to "
    "closed, yellow closed to open, red open to open."
)


def cue_geometry(size: int) -> dict[str, int]:
    """Stroke sizes scaled with the image so the cue stays readable at 64, 128 and 256 px."""
    return {
        "thickness": max(2, round(size / 40)),
        "tip": max(5, round(size / 12)),
        "radius": max(4, round(size / 14)),
    }


def to_pixels(point: tuple[float, float], size: int) -> tuple[int, int]:
    x, y = point
    return (int(round(np.clip(x, 0, 1) * (size - 1))), int(round(np.clip(y, 0, 1) * (size - 1))))


def draw_cue(
    image: np.ndarray,
    start_point: tuple[float, float],
    end_point: tuple[float, float],
    gripper_transition: str,
    cue: str = "arrow",
    alpha: float = CUE_ALPHA,
) -> np.ndarray:
    """Return a copy of ``image`` (H, W, 3 uint8 RGB, square) with the cue blended in.

    Points are normalised (x, y) in [0, 1]. The marker is drawn into a mask, then blended with
    ``alpha`` only where the mask is set, so the frame stays visible under it.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    if gripper_transition not in CUE_COLOURS:
        raise ValueError(f"unknown gripper transition {gripper_transition!r}; expected one of {list(CUE_COLOURS)}")
    size = image.shape[0]
    geo = cue_geometry(size)
    mask = np.zeros(image.shape[:2], dtype=np.uint8)
    p0, p1 = to_pixels(start_point, size), to_pixels(end_point, size)
    if cue == "circle":
        cv2.circle(mask, p0, geo["radius"], 255, geo["thickness"], lineType=cv2.LINE_8)
    elif cue == "arrow":
        length = max(1.0, float(np.hypot(p1[0] - p0[0], p1[1] - p0[1])))
        cv2.arrowedLine(mask, p0, p1, 255, geo["thickness"], line_type=cv2.LINE_8,
                        tipLength=min(0.5, geo["tip"] / length))
    else:
        raise ValueError(f"unknown cue {cue!r}; expected 'arrow' or 'circle'")
    colour = np.array(CUE_COLOURS[gripper_transition], dtype=np.float32)
    out = image.astype(np.float32)
    sel = mask > 0
    out[sel] = alpha * colour + (1.0 - alpha) * out[sel]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def draw_transition(image: np.ndarray, transition) -> np.ndarray:
    """Draw the cue of an annotated :class:`~sweet_pipeline.keyframes.annotate.Transition`."""
    return draw_cue(image, transition.start_point, transition.end_point, transition.gripper_transition, transition.cue)


def keyframe_strip(frames: list[np.ndarray], labels: list[str] | None = None, height: int = 128) -> np.ndarray:
    """Concatenate frames side by side (resized to ``height``) with optional labels: a preview."""
    tiles = []
    for i, frame in enumerate(frames):
        tile = cv2.resize(frame, (height, height), interpolation=cv2.INTER_NEAREST)
        tile = np.ascontiguousarray(tile)
        if labels:
            cv2.putText(tile, labels[i], (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 2, cv2.LINE_AA)
            cv2.putText(tile, labels[i], (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
        tiles.append(np.full((height, 2, 3), 255, dtype=np.uint8))
    return np.concatenate(tiles[:-1], axis=1)
