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



def version_of(context) -> str:
    """The running asset's full code version (code + configuration hash), as recorded in its manifest."""
    return context.assets_def.code_versions_by_key[context.asset_key]


def loss_plot(losses: list[float]) -> np.ndarray:
    """A small log-loss curve (moving average of 20 steps) for the Dagster UI."""
    h, w = 160, 400
    img = np.full((h, w, 3), 255, np.uint8)
    if not losses:
        cv2.putText(img, "no training steps", (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        return img
    y = np.log10(np.maximum(np.convolve(losses, np.ones(20) / 20, mode="valid") if len(losses) > 20 else losses, 1e-6))
    lo, hi = float(y.min()), float(y.max()) + 1e-9
    pts = np.stack([np.linspace(5, w - 5, len(y)), h - 10 - (y - lo) / (hi - lo) * (h - 30)], 1).astype(np.int32)
    cv2.polylines(img, [pts], False, (30, 90, 200), 1, cv2.LINE_AA)
    cv2.putText(img, f"log10 loss {hi:.2f} .. {lo:.2f}", (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return img


def training_result(context, store, name: str, partition: str | None, inputs: dict, summary: dict, save,
                    parameter_counts: tuple[int, int] | None, extra_metadata: dict | None = None):
    """Store a trained model atomically (``save(directory)``) with its training summary and loss curve;
    the MaterializeResult with the usual training metadata."""
    from dagster import DataVersion, MaterializeResult

    from resources.artifacts import save_training_summary

    with store.write(name, partition, inputs=inputs, code_version=version_of(context)) as tmp:
        save(tmp)
        save_training_summary(tmp, summary)
        preview = preview_metadata(loss_plot(summary["losses"]), tmp / "loss.png")
    losses = summary["losses"]
    metadata = {"steps": summary.get("steps_done", len(losses)), "resumed_from": summary["resumed_from"],
                "train_seconds": MetadataValue.float(round(summary.get("total_seconds", summary["seconds"]), 1)),
                "inputs": MetadataValue.json(inputs), **preview, **(extra_metadata or {})}
    if losses:
        metadata["final_loss"] = MetadataValue.float(float(np.mean(losses[-50:])))
    if parameter_counts:
        metadata["parameters"], metadata["trainable_parameters"] = parameter_counts
    return MaterializeResult(data_version=DataVersion(store.data_version(name, partition)), metadata=metadata)


def renderer_retry_policy():
    """Retries for the stages that start an offscreen renderer (EGL/OSMesa start-up fails now and then on
    a loaded machine): two more tries, 10 s then 20 s (+- jitter). A bad input fails the same way each
    try and its named error stays in the run log."""
    from dagster import Backoff, Jitter, RetryPolicy

    return RetryPolicy(max_retries=2, delay=10, backoff=Backoff.EXPONENTIAL, jitter=Jitter.PLUS_MINUS)


def metric_cell(value: float | None) -> str:
    """A metric table cell: two decimals, or "n/a" where the metric is unavailable (recorded episodes)."""
    return "n/a" if value is None else f"{value:.2f}"
