"""Declaring a library configuration field once: its default, what it means and its bounds.

A library dataclass (``PredictorSettings``, ``PredictorTrainConfig``, ``FilterThresholds``) declares
each field with ``setting(...)``; ``check_settings`` enforces the bounds when the object is built,
and the pipeline's configuration (``resources.config``) builds its sections from the same fields, so
a setting has one name, one default and one set of bounds wherever it is read.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any


def setting(default: Any = dataclasses.MISSING, help: str = "", *, ge: float | None = None,
            gt: float | None = None, le: float | None = None, choices: Sequence[Any] | None = None,
            default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with its meaning (``help``) and bounds (``ge``/``gt``/``le``, ``choices``)."""
    metadata = {"help": help, "ge": ge, "gt": gt, "le": le, "choices": tuple(choices) if choices else None}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def check_settings(obj: Any) -> None:
    """Raise ``ValueError`` naming the field for any value outside its declared bounds (every element
    of a list or tuple field is checked)."""
    for f in dataclasses.fields(obj):
        value, meta = getattr(obj, f.name), f.metadata
        values = value if isinstance(value, list | tuple) else [value]
        for v in values:
            if meta.get("choices") and v not in meta["choices"]:
                raise ValueError(f"{f.name} = {value!r}: choose one of {', '.join(map(repr, meta['choices']))}")
            if v is None or isinstance(v, bool) or not isinstance(v, int | float):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{f.name} = {value!r}: must be a finite number")
            if meta.get("ge") is not None and v < meta["ge"]:
                raise ValueError(f"{f.name} = {value!r}: must be >= {meta['ge']}")
            if meta.get("gt") is not None and v <= meta["gt"]:
                raise ValueError(f"{f.name} = {value!r}: must be > {meta['gt']}")
            if meta.get("le") is not None and v > meta["le"]:
                raise ValueError(f"{f.name} = {value!r}: must be <= {meta['le']}")
