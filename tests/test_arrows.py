import numpy as np
import pytest

from sweet_pipeline.keyframes.arrows import CUE_ALPHA, CUE_COLOURS, cue_geometry, draw_cue, to_pixels


def _background(size: int, value: int = 100) -> np.ndarray:
    return np.full((size, size, 3), value, dtype=np.uint8)


def _blend(colour, value=100):
    return np.rint(CUE_ALPHA * np.array(colour, dtype=np.float32) + (1 - CUE_ALPHA) * value).astype(np.uint8)


@pytest.mark.parametrize("size", [64, 128, 256])
@pytest.mark.parametrize("transition", list(CUE_COLOURS))
def test_arrow_endpoints_carry_the_transition_colour(size, transition):
    start, end = (0.2, 0.3), (0.7, 0.8)
    out = draw_cue(_background(size), start, end, transition, "arrow")
    for point in (start, end):
        x, y = to_pixels(point, size)
        assert out[y, x].tolist() == _blend(CUE_COLOURS[transition]).tolist(), (size, transition, point)
    # far from the cue the frame is untouched
    assert out[0, size - 1].tolist() == [100, 100, 100]


def test_colours_are_the_release_convention():
    assert CUE_COLOURS == {"open->closed": (0, 255, 0), "closed->closed": (0, 0, 255),
                           "closed->open": (255, 255, 0), "open->open": (255, 0, 0)}


@pytest.mark.parametrize("size", [64, 128, 256])
def test_cue_is_readable_at_every_size(size):
    """Readable = a stroke at least 2 px wide, and an arrow head wider than the shaft."""
    out = draw_cue(_background(size), (0.2, 0.5), (0.8, 0.5), "open->closed", "arrow")
    marked = np.any(out != 100, axis=2)
    assert cue_geometry(size)["thickness"] >= 2
    shaft_col = to_pixels((0.4, 0.5), size)[0]
    head_col = to_pixels((0.8, 0.5), size)[0] - cue_geometry(size)["tip"] // 2
    assert marked[:, head_col].sum() > marked[:, shaft_col].sum() >= 2


def test_circle_marks_the_point_and_leaves_its_centre():
    size = 128
    out = draw_cue(_background(size), (0.5, 0.5), (0.5, 0.5), "closed->open", "circle")
    cx, cy = to_pixels((0.5, 0.5), size)
    r = cue_geometry(size)["radius"]
    assert out[cy, cx].tolist() == [100, 100, 100]
    assert out[cy, cx + r].tolist() == _blend(CUE_COLOURS["closed->open"]).tolist()


def test_drawing_is_deterministic_and_keeps_the_input():
    img = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    before = img.copy()
    a = draw_cue(img, (0.1, 0.1), (0.9, 0.6), "closed->closed")
    b = draw_cue(img, (0.1, 0.1), (0.9, 0.6), "closed->closed")
    assert np.array_equal(a, b) and np.array_equal(img, before)


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="gripper transition"):
        draw_cue(_background(64), (0, 0), (1, 1), "half-open")
    with pytest.raises(ValueError, match="cue"):
        draw_cue(_background(64), (0, 0), (1, 1), "open->open", "square")
    with pytest.raises(ValueError, match="uint8"):
        draw_cue(np.zeros((64, 64, 3), dtype=np.float32), (0, 0), (1, 1), "open->open")
