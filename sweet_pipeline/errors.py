"""One error type for bad user input, and the boundary that turns library exceptions into it.

Every reader of a user's file (HDF5, JSON, images, safetensors, model XML) goes through
:func:`reading`, so whatever h5py, OpenCV, PIL, safetensors or json raise reaches the user as
``FILE: episode E: field F: what is wrong`` (the CLI prints it and exits 2, no traceback).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class InputError(ValueError):
    """Bad input; the message names the file and, where there is one, the episode and the field."""

    def __init__(self, path: str | Path, problem: str, episode: object = None, field: str | None = None) -> None:
        where = [str(path)] + ([f"episode {episode}"] if episode is not None else []) \
            + ([f"field {field!r}"] if field else [])
        super().__init__(": ".join([*where, problem]))
        self.path, self.episode, self.field, self.problem = str(path), episode, field, problem


def _library_errors() -> tuple[type[BaseException], ...]:
    from xml.etree.ElementTree import ParseError  # a SyntaxError, not a ValueError

    errors: list[type[BaseException]] = [OSError, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError,
                                         ValueError, EOFError, ParseError]
    try:
        import cv2

        errors.append(cv2.error)
    except ImportError:  # pragma: no cover
        pass
    try:
        from safetensors import SafetensorError

        errors.append(SafetensorError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from PIL import Image, UnidentifiedImageError

        errors += [UnidentifiedImageError, Image.DecompressionBombError]
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


@contextmanager
def reading(path: str | Path, what: str, episode: object = None, field: str | None = None) -> Iterator[None]:
    """Run the block; any library exception becomes an ``InputError`` naming ``path`` (and episode/field),
    saying it is not a readable ``what``. Our own ``InputError`` (and its subclasses) pass through."""
    try:
        yield
    except InputError:
        raise
    except _library_errors() as exc:
        detail = str(exc).strip() or type(exc).__name__
        raise InputError(path, f"not a readable {what} ({type(exc).__name__}: {detail})", episode, field) from exc


def finite_in(value: float, low: float, high: float, path: str, field: str) -> float:
    """``value`` if finite and inside [low, high], else an ``InputError`` naming ``field``."""
    if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
        raise InputError(path, f"{value!r} is not a finite number in [{low}, {high}]", field=field)
    return float(value)
