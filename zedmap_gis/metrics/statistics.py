"""Robust statistics of height differences (metres): NMAD, error summaries, errors by
distance to the height steps."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .masks import step_distance

#: NMAD = NMAD_FACTOR * median(|v - median(v)|): the standard deviation for normal errors.
NMAD_FACTOR = 1.4826
#: Bands of distance to the nearest height step (cells): from, to, name.
STEP_BANDS = ((0.0, 0.5, "on a step"), (0.5, 1.5, "next cell"), (1.5, math.inf, "farther"))


def nmad(values: np.ndarray) -> float:
    """Normalised median absolute deviation: 1.4826 * median(|v - median(v)|) (NaN if empty)."""
    v = np.asarray(values, dtype=float).ravel()
    if v.size == 0:
        return float("nan")
    return float(NMAD_FACTOR * np.median(np.abs(v - np.median(v))))


def error_stats(d: np.ndarray) -> dict[str, float]:
    """Summary of differences ``d`` (metres): count, mean, median, std, RMSE, NMAD, |d| quantiles."""
    d = np.asarray(d, dtype=float).ravel()
    if d.size == 0:
        nan = float("nan")
        return {"n": 0, "mean": nan, "median": nan, "std": nan, "rmse": nan, "nmad": nan,
                "mae": nan, "abs_p68": nan, "abs_p95": nan, "max_abs": nan}
    a = np.abs(d)
    return {
        "n": int(d.size),
        "mean": float(d.mean()),
        "median": float(np.median(d)),
        "std": float(d.std()),
        "rmse": float(np.sqrt(np.mean(d * d))),
        "nmad": nmad(d),
        "mae": float(a.mean()),
        "abs_p68": float(np.quantile(a, 0.683)),
        "abs_p95": float(np.quantile(a, 0.95)),
        "max_abs": float(a.max()),
    }


def error_by_step_distance(d: np.ndarray, reference: np.ndarray, step: float = 0.5) -> list[dict[str, Any]]:
    """The height differences ``d`` (metres, NaN where not compared) split by the cells'
    distance to the height steps of ``reference`` (same grid; :func:`step_distance`):
    cells on a step, the next cells, and the rest. Per band: cells, share of the cells,
    RMSE, share of the squared error, and the shares more than 0.5 m too high / too low."""
    dist = step_distance(reference, step)
    ok = np.isfinite(d)
    sse = float(np.sum(d[ok] ** 2))
    n = max(int(ok.sum()), 1)
    out = []
    for lo, hi, name in STEP_BANDS:
        e = d[ok & (dist >= lo) & (dist < hi)]
        has = e.size > 0
        out.append({
            "band": name, "cells": int(e.size), "share_of_cells": e.size / n,
            "rmse_m": float(np.sqrt(np.mean(e ** 2))) if has else float("nan"),
            "share_of_squared_error": float(np.sum(e ** 2) / sse) if sse > 0 else 0.0,
            "too_high_0.5m": float(np.mean(e > 0.5)) if has else float("nan"),
            "too_low_0.5m": float(np.mean(e < -0.5)) if has else float("nan"),
        })
    return out
