"""Success-rate tables with Wilson 95 % intervals, from closed-loop trial records."""

from __future__ import annotations

import numpy as np

# an object that never rose this far above its start was never picked up: the trial failed in the grasp
LIFTED_M = 0.02


def wilson_interval(successes: int, trials: int, alpha: float = 0.05) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (statsmodels; well behaved at 0 % and 100 %)."""
    from statsmodels.stats.proportion import proportion_confint

    if trials == 0:
        return 0.0, 1.0
    low, high = proportion_confint(successes, trials, alpha=alpha, method="wilson")
    return float(low), float(high)


def success_table(results: list[dict]) -> list[dict]:
    """One row per (task, variant, target, mode, cues): trials, successes, rate, Wilson CI, endpoint MSE (m^2),
    and the failures split by where they happened: never lifted (the object never rose ``LIFTED_M`` above
    its start: the grasp) or after a lift (carry, place or release); None for trials recorded before
    the lift was."""
    cells: dict[tuple, list[dict]] = {}
    for r in results:
        if "success" in r:
            cells.setdefault((r["task"], r["variant"], r["target"], r["mode"], r.get("cues", "expert")), []).append(r)
    rows = []
    for (task, variant, target, mode, cues), rs in cells.items():
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        lo, hi = wilson_interval(k, n)
        endpoint = [r["endpoint_mse"] for r in rs if r.get("endpoint_mse") is not None]
        failed = [r for r in rs if not r["success"]]
        known = all(r.get("object_lift_m") is not None for r in failed)
        never_lifted = sum(r["object_lift_m"] < LIFTED_M for r in failed) if known else None
        rows.append({"task": task, "variant": variant, "target": target, "mode": mode, "cues": cues,
                     "trials": n, "successes": k,
                     "success_rate": k / n, "ci_low": lo, "ci_high": hi,
                     "endpoint_mse": float(np.mean(endpoint)) if endpoint else None,
                     "failed_never_lifted": never_lifted,
                     "failed_after_lift": len(failed) - never_lifted if known else None,
                     "seconds_per_trial": float(np.mean([r["seconds"] for r in rs]))})
    return rows
