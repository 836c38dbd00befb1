"""Metadata helpers: preview images as PNG files next to the artifact and inline markdown."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import numpy as np
from dagster import MetadataValue


def preview_metadata(image_rgb: np.ndarray, path: Path, key: str = "preview") -> dict:
    """Write ``image_rgb`` to ``path`` and return metadata (under ``key``) that shows it in the Dagster UI."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image_rgb[:, :, ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding of the preview failed")
    path.write_bytes(png.tobytes())
    b64 = base64.b64encode(png.tobytes()).decode()
    return {key: MetadataValue.md(f"![{key}](data:image/png;base64,{b64})")}

