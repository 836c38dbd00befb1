"""Success-rate tables with Wilson 95 % intervals, from closed-loop trial records."""

from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (well behaved at 0 % and 100 %)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low, high = max(0.0, centre - half), min(1.0, centre + half)
    # at 0 % / 100 % the bound is exactly 0 / 1; in floats centre + half can land a hair below 1,
    # which put the rate outside its own interval (a negative error bar in the report's plot)
    return (0.0 if successes == 0 else low), (1.0 if successes == trials else high)


def success_table(results: list[dict]) -> list[dict]:
    """One row per (task, variant, target, mode): trials, successes, rate, Wilson CI, endpoint MSE (m^2)."""
    cells: dict[tuple, list[dict]] = {}
    for r in results:
        if "success" in r:
            cells.setdefault((r["task"], r["variant"], r["target"], r["mode"]), []).append(r)
    rows = []
    for (task, variant, target, mode), rs in cells.items():
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        lo, hi = wilson_interval(k, n)
        endpoint = [r["endpoint_mse"] for r in rs if r.get("endpoint_mse") is not None]
        rows.append({"task": task, "variant": variant, "target": target, "mode": mode, "trials": n, "successes": k,
                     "success_rate": k / n, "ci_low": lo, "ci_high": hi,
                     "endpoint_mse": float(np.mean(endpoint)) if endpoint else None,
                     "seconds_per_trial": float(np.mean([r["seconds"] for r in rs]))})
    return rows
