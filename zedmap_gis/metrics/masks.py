"""Cell masks of a DSM: the surveyed area (convex hull of the valid cells, the extent, a
polygon), the local standard deviation of the heights, the distance to height steps.

Masks are boolean arrays on the raster's grid; polygons are shapely geometries
in the raster's CRS (metres).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage

from ..errors import ZedmapError
from ..model import Raster
from .heights import heights_of

#: The surveyed areas :func:`area_mask` names.
AREA_MODES = ("hull", "extent")


def _row_end_corners(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Corners (col, row; pixel-edge coordinates) of the first and last valid cell of each
    row (the only cells that can carry convex-hull vertices), with the rows and their
    first / last valid columns."""
    cols = valid.shape[1]
    r_idx = np.nonzero(valid.any(axis=1))[0]
    first = np.argmax(valid[r_idx], axis=1)
    last = cols - 1 - np.argmax(valid[r_idx, ::-1], axis=1)
    pts = []
    for dr in (0.0, 1.0):
        pts.append(np.column_stack([first, r_idx + dr]))
        pts.append(np.column_stack([last + 1.0, r_idx + dr]))
    return np.unique(np.concatenate(pts).astype(float), axis=0), r_idx, first, last


def hull_mask(valid: np.ndarray) -> np.ndarray:
    """Cells whose centre lies inside the convex hull of the valid cells (their full squares).

    The hull is taken over the corners of the valid cells, so every valid cell
    is inside; an empty or all-valid grid returns ``valid`` / all True.
    """
    cols = valid.shape[1]
    if not valid.any():
        return np.zeros_like(valid)
    pts, r_idx, first, last = _row_end_corners(valid)
    try:
        from scipy.spatial import ConvexHull, QhullError

        hull = ConvexHull(pts)
    except (QhullError, ValueError):  # degenerate (a single row or column of cells)
        r0, r1 = r_idx.min(), r_idx.max()
        out = np.zeros_like(valid)
        out[r0 : r1 + 1, first.min() : last.max() + 1] = True
        return out
    # Cell centres (c + 0.5, r + 0.5) inside every half-plane a x + b y + c <= 0:
    # per row an interval of columns.
    out = np.zeros_like(valid)
    r_lo, r_hi = int(r_idx.min()), int(r_idx.max())
    yc = np.arange(r_lo, r_hi + 1) + 0.5
    lo = np.full(yc.shape, -np.inf)
    hi = np.full(yc.shape, np.inf)
    tol = 1e-9
    for a, b, c in hull.equations:
        rhs = -c - b * yc + tol
        if a > 1e-12:
            hi = np.minimum(hi, rhs / a)
        elif a < -1e-12:
            lo = np.maximum(lo, rhs / a)
        else:  # horizontal edge: the whole row is in or out
            hi = np.where(rhs >= 0, hi, -np.inf)
    # Centre x = col + 0.5 in [lo, hi]  ->  col in [ceil(lo - 0.5), floor(hi - 0.5)].
    c0 = np.clip(np.ceil(lo - 0.5), 0, cols).astype(np.int64)
    c1 = np.clip(np.floor(hi - 0.5), -1, cols - 1).astype(np.int64)
    for k, r in enumerate(range(r_lo, r_hi + 1)):
        if c1[k] >= c0[k]:
            out[r, c0[k] : c1[k] + 1] = True
    return out | valid


def polygon_mask(polygon: Any, transform: Any, shape: tuple[int, int]) -> np.ndarray:
    """Cells of a grid (``transform``, ``shape``) whose centre lies in a shapely polygon (CRS metres)."""
    from rasterio.features import rasterize

    if polygon is None or polygon.is_empty:
        return np.zeros(shape, bool)
    return rasterize([(polygon, 1)], out_shape=shape, transform=transform, fill=0,
                     all_touched=False, dtype="uint8").astype(bool)


def area_mask(
    valid: np.ndarray, area: str | np.ndarray | Any = "hull", transform: Any = None
) -> tuple[np.ndarray, str]:
    """The surveyed-area cells for :func:`dsm_quality` and a word saying which denominator it is."""
    if isinstance(area, str):
        if area == "hull":
            return hull_mask(valid), "convex hull of the valid cells"
        if area == "extent":
            return np.ones_like(valid), "whole raster extent"
        raise ZedmapError(f"area must be one of {', '.join(AREA_MODES)}, a mask or a polygon, not {area!r}")
    if isinstance(area, np.ndarray):
        m = np.asarray(area, bool)
        if m.shape != valid.shape:
            raise ZedmapError(f"area mask has shape {m.shape}, the DSM {valid.shape}")
        return m, "given mask"
    if hasattr(area, "geom_type"):
        if transform is None:
            raise ZedmapError("a polygon area needs the raster's transform")
        return polygon_mask(area, transform, valid.shape), "given polygon"
    raise ZedmapError(f"unsupported area {type(area).__name__}")


def hull_polygon(raster: Raster) -> Any:
    """Convex hull of the valid cells of ``raster`` as a shapely polygon in its CRS (metres)."""
    from shapely.geometry import MultiPoint

    _, valid = heights_of(raster)
    if not valid.any():
        return MultiPoint([]).convex_hull
    pix, _, _, _ = _row_end_corners(valid)
    t = raster.transform
    x = t.a * pix[:, 0] + t.b * pix[:, 1] + t.c
    y = t.d * pix[:, 0] + t.e * pix[:, 1] + t.f
    return MultiPoint(np.column_stack([x, y])).convex_hull


def local_std(
    z: np.ndarray, valid: np.ndarray, window: int = 3, min_valid: int | None = None, block_rows: int = 1024
) -> np.ndarray:
    """Per-cell population std (metres) of the valid heights in the ``window x window``
    neighbourhood; NaN at invalid cells and where fewer than ``min_valid`` cells are valid.

    Cells outside the raster count as invalid (no padding by reflection). Box sums run in
    float64 on blocks of ``block_rows`` rows (plus the window's halo) to bound memory.
    """
    k = int(window)
    if k < 3 or k % 2 == 0:
        raise ZedmapError(f"the local window must be an odd size of at least 3 cells (got {window})")
    if min_valid is None:
        min_valid = k * k // 2 + 1
    if not 1 <= min_valid <= k * k:
        raise ZedmapError(f"min_valid must be between 1 and {k * k} (got {min_valid})")
    out = np.full(z.shape, np.nan)
    if not valid.any():
        return out
    ref = float(np.mean(z[valid]))  # centre the heights for numerical stability
    rows = z.shape[0]
    halo = k // 2
    n = k * k
    for r0 in range(0, rows, block_rows):
        r1 = min(rows, r0 + block_rows)
        a0, a1 = max(0, r0 - halo), min(rows, r1 + halo)
        v = valid[a0:a1]
        h = np.where(v, z[a0:a1] - ref, 0.0)
        w = v.astype(np.float64)
        # Rows beyond the raster (top/bottom halo missing at its edges) are zero = invalid.
        cnt = np.rint(ndimage.uniform_filter(w, size=k, mode="constant", cval=0.0) * n)
        s1 = ndimage.uniform_filter(h, size=k, mode="constant", cval=0.0) * n
        s2 = ndimage.uniform_filter(h * h, size=k, mode="constant", cval=0.0) * n
        sl = slice(r0 - a0, r0 - a0 + (r1 - r0))
        cnt, s1, s2, vb = cnt[sl], s1[sl], s2[sl], v[sl]
        ok = vb & (cnt >= min_valid)
        mean = s1[ok] / cnt[ok]
        var = np.maximum(s2[ok] / cnt[ok] - mean * mean, 0.0)
        blk = np.full(cnt.shape, np.nan)
        blk[ok] = np.sqrt(var)
        out[r0:r1] = blk
    return out


def step_distance(heights: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Distance in cells from every cell to the nearest cell on a height step: a cell
    with a 4-neighbour more than ``step`` metres higher or lower (NaN = unknown)."""
    z = np.asarray(heights, dtype=np.float64)
    on = np.zeros(z.shape, bool)
    with np.errstate(invalid="ignore"):
        gx = np.abs(np.diff(z, axis=1)) > step
        gy = np.abs(np.diff(z, axis=0)) > step
    on[:, :-1] |= gx
    on[:, 1:] |= gx
    on[:-1] |= gy
    on[1:] |= gy
    if not on.any():
        return np.full(z.shape, np.inf)
    return ndimage.distance_transform_edt(~on)
