"""Which ground cells a set of simulated frames can see: the ceiling on a DSM's completeness.

A DSM made from the depth maps of some frames can only hold the surface
those frames see. On a simulated flight this is known exactly: a cell of a
grid over the true DSM is *seen* by a frame when the true surface point at
the cell (its centre, at the true maximum height in the cell) projects into
the frame (true pose, true camera) and the frame's true depth map there
reaches that point (within ``tol`` metres of z-depth). Cells hidden behind
buildings or trees, and cells outside every frame, are not seen.

:func:`seen_completeness` then measures a DSM against that ceiling: the
fraction of seen cells where the DSM has a value (after removing the DSM's
horizontal offset from the truth), next to the fraction of all cells in
the area that the frames see at all.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..io.cog import read_raster
from ..metrics.heights import heights_of, sample
from ..metrics.reference import aggregate_max
from ..model import Raster
from .core import SimResult


def seen_mask(sim: SimResult, frames: list[str], cell: float, tol: float = 0.3) -> tuple[np.ndarray, Raster]:
    """Cells (``cell`` metres, over the true DSM's extent) that any of ``frames`` sees.

    Returns the boolean mask and the true DSM aggregated to that grid (max per
    cell, CRS metres), whose transform the mask shares.
    """
    if sim.dsm is None:
        raise ValueError("the simulated flight has no true DSM")
    truth = aggregate_max(read_raster(sim.dsm), cell)
    z, valid = heights_of(truth)
    rows, cols = z.shape
    t = truth.transform
    rr, cc = np.nonzero(valid)
    X = np.column_stack([t.c + (cc + 0.5) * t.a, t.f + (rr + 0.5) * t.e, z[rr, cc]])
    seen = np.zeros(len(X), bool)
    cam = sim.camera
    for name in frames:
        pose = sim.poses[name]
        depth = np.load(sim.depth[name])
        Xc = (X - pose.C) @ pose.R.T
        front = Xc[:, 2] > 0.1
        uv = np.full((len(X), 2), -1.0)
        uv[front] = cam.project(Xc[front])
        h, w = depth.shape
        u = np.rint(uv[:, 0] * (w / cam.width)).astype(np.int64)
        v = np.rint(uv[:, 1] * (h / cam.height)).astype(np.int64)
        ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.full(len(X), np.nan)
        d[ok] = depth[v[ok], u[ok]]
        seen |= ok & (np.abs(d - Xc[:, 2]) < tol)
    mask = np.zeros((rows, cols), bool)
    mask[rr[seen], cc[seen]] = True
    return mask, truth


def seen_completeness(
    dsm: Raster, sim: SimResult, frames: list[str], offset_xy: tuple[float, float] = (0.0, 0.0),
    cell: float | None = None, tol: float = 0.3,
) -> dict[str, Any]:
    """The DSM's completeness over the cells ``frames`` see (see the module docstring).

    ``offset_xy`` is the DSM's horizontal displacement from the truth (metres,
    estimate minus reference, as :func:`zedmap_gis.metrics.compare_dsm`
    reports it); ``cell`` defaults to the DSM's own cell size.
    """
    cell = float(abs(dsm.transform.a)) if cell is None else float(cell)
    mask, truth = seen_mask(sim, frames, cell, tol)
    z, valid = heights_of(dsm)
    t = truth.transform
    rr, cc = np.nonzero(mask)
    x = t.c + (cc + 0.5) * t.a + offset_xy[0]
    y = t.f + (rr + 0.5) * t.e + offset_xy[1]
    have = np.isfinite(sample(z, valid, dsm.transform, x, y, method="nearest"))
    _, tvalid = heights_of(truth)
    return {
        "frames": len(frames),
        "cell_m": cell,
        "tolerance_m": tol,
        "seen_cells": int(mask.sum()),
        "completeness_of_seen": float(have.mean()) if len(have) else float("nan"),
        "seen_fraction_of_truth": float(mask.sum() / max(int(tvalid.sum()), 1)),
    }
