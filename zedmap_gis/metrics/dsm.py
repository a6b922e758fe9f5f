"""DSM quality (paper Eq. 5 to 7) and comparison with a reference DSM.

Heights are metres; cells are those of the raster's grid. A cell is *valid*
when its value is finite and differs from the raster's ``nodata``.

Paper metrics on one DSM (:func:`dsm_quality`):

* coverage (Eq. 5) = valid cells / cells of the surveyed area. The surveyed
  area (parameter ``area``) is ``"hull"`` (default: cells whose centre lies in
  the convex hull of the valid cells, so holes inside the surveyed block
  count as missing and the empty corners of a north-up grid do not),
  ``"extent"`` (every cell of the raster) or a boolean mask / shapely polygon
  in the raster's CRS.
* global standard deviation (Eq. 6) = population standard deviation
  (``ddof = 0``) of the valid heights.
* NMAD = 1.4826 * median(|h - median(h)|) of the valid heights.
* mean local standard deviation (Eq. 7) = mean over valid cells of the
  population standard deviation of the valid heights in the ``k x k`` window
  centred on the cell (cells beyond the raster border count as invalid); a
  window enters only when it holds at least ``min_valid`` valid cells
  (default: more than half of the window).

Reference comparison (:func:`compare_dsm`): a reference finer than the
estimate is first aggregated onto the estimate's lattice with the DSM's own
max-per-cell rule, its cells taken as surface samples at their centres or,
for a height field of flat-topped columns such as the simulator's scene, as
columns that count in every cell they overlap (:func:`reference_surface`).
The alignment is searched with the estimate sampled at
the reference's cell centres (bilinear or nearest, in the reference CRS);
the statistics are then taken on the estimate's own cells, the fine
reference moved by the alignment and aggregated there (no interpolation
across height steps: a flawless DSM scores zero), or, for a reference that
is not finer, at the reference's cells. The height difference is
``d = estimate - reference`` on cells valid in both.
Alignment ``none`` reports ``d`` as is, ``vertical`` removes the median of
``d`` (the estimate's vertical offset, reported), ``xyz`` also searches the
horizontal displacement of the estimate (coarse to fine, minimising the
median absolute deviation of ``d``, then refined over every cell, height
steps included, under a soft L1 loss: the flat cells alone say little about
a horizontal misfit), ``rigid`` then also a rotation (yaw
about the vertical and two small tilts) and ``similarity`` a scale as well:
the shape of a GNSS-georeferenced surface is then compared with the
reference without the georeferencing error (which GNSS noise bounds, and
which is reported). The offset is always reported as the displacement of
the estimate relative to the reference (estimate minus reference, metres),
next to the raw and the aligned RMSE / NMAD.
Completeness = reference cells valid in both / valid reference cells inside
the estimate's surveyed area (its convex hull by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from ..errors import ZedmapError
from ..model import Raster

NMAD_FACTOR = 1.4826
ALIGN_MODES = ("none", "vertical", "xyz", "rigid", "similarity")
AREA_MODES = ("hull", "extent")
# Scale of the soft L1 loss (in cells) of the alignment's last refinement over every cell.
EDGE_LOSS_CELLS = 4.0
# Gaussian smoothings (cells) of both surfaces for the first passes of that refinement.
SMOOTH_CELLS = (4.0, 2.0, 1.0)
# Rows of a fine reference rasterised at a time (bounds the memory of its samples).
REFERENCE_CHUNK_ROWS = 4096
# How a reference's cells stand for its surface (see reference_surface), and its tag.
REFERENCE_SURFACES = ("points", "columns")
SURFACE_TAG = "ZEDMAP_SURFACE"
# A column's corners are sampled this fraction of a cell inside it (so that a corner on a
# coarser cell's edge falls in the cell the column overlaps, not in its neighbour).
COLUMN_INSET = 1e-6


# --------------------------------------------------------------------------
# Robust statistics
# --------------------------------------------------------------------------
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


# --------------------------------------------------------------------------
# Valid cells and surveyed area
# --------------------------------------------------------------------------
def heights_of(raster: Raster | np.ndarray, nodata: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The height band (rows, cols) as float64 with NaN at invalid cells, and the valid mask."""
    if isinstance(raster, Raster):
        data = np.asarray(raster.data)
        nodata = raster.nodata if nodata is None else nodata
        if data.ndim == 3:
            data = data[0]
    else:
        data = np.asarray(raster)
    if data.ndim != 2:
        raise ZedmapError(f"a DSM must be a 2D height grid, got shape {data.shape}")
    z = data.astype(np.float64, copy=True)
    valid = np.isfinite(z)
    if nodata is not None and np.isfinite(nodata):
        valid &= z != nodata
    z[~valid] = np.nan
    return z, valid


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


# --------------------------------------------------------------------------
# Eq. 5 to 7
# --------------------------------------------------------------------------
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


def dsm_quality(
    dsm: Raster | np.ndarray,
    window: int = 3,
    area: str | np.ndarray | Any = "hull",
    nodata: float | None = None,
    min_valid: int | None = None,
) -> dict[str, Any]:
    """Paper Eq. 5 to 7 on one DSM (heights in metres); see the module docstring.

    Returns a JSON-ready dict: ``coverage`` (fraction, 0 to 1), ``n_valid``,
    ``n_area`` (cells of the surveyed area), ``area`` (which denominator),
    ``std``, ``nmad``, ``mean``, ``median``, ``min``, ``max`` (metres),
    ``mean_local_std`` (metres) over ``n_local`` cells with window ``window``,
    ``cell_size`` (metres, when the raster has a transform).
    """
    z, valid = heights_of(dsm, nodata)
    transform = dsm.transform if isinstance(dsm, Raster) else None
    mask, area_desc = area_mask(valid, area, transform)
    n_area = int(mask.sum())
    n_valid_area = int((valid & mask).sum())
    h = z[valid]
    ls = local_std(z, valid, window, min_valid)
    ls_ok = np.isfinite(ls)
    nan = float("nan")
    out: dict[str, Any] = {
        "coverage": n_valid_area / n_area if n_area else nan,
        "n_valid": int(valid.sum()),
        "n_area": n_area,
        "n_cells": int(valid.size),
        "area": area_desc,
        "std": float(h.std()) if h.size else nan,
        "nmad": nmad(h),
        "mean": float(h.mean()) if h.size else nan,
        "median": float(np.median(h)) if h.size else nan,
        "min": float(h.min()) if h.size else nan,
        "max": float(h.max()) if h.size else nan,
        "window": int(window),
        "mean_local_std": float(ls[ls_ok].mean()) if ls_ok.any() else nan,
        "n_local": int(ls_ok.sum()),
    }
    if transform is not None:
        out["cell_size"] = float(math.sqrt(abs(transform.a * transform.e - transform.b * transform.d)))
    return out


# --------------------------------------------------------------------------
# Sampling a raster at CRS coordinates
# --------------------------------------------------------------------------
def _same_crs(a: str | None, b: str | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if a == b:
        return True
    from pyproj import CRS

    return CRS.from_user_input(a) == CRS.from_user_input(b)


def sample(
    z: np.ndarray, valid: np.ndarray, transform: Any, x: np.ndarray, y: np.ndarray,
    method: str = "bilinear",
) -> np.ndarray:
    """Heights of grid ``z`` at CRS points (x, y) (metres); NaN where not known.

    ``bilinear`` weights the four surrounding cell centres, renormalised over
    the valid ones and NaN when they carry less than half of the weight (as
    GDAL does with nodata); ``nearest`` takes the cell containing the point.
    """
    inv = ~transform
    col = inv.a * x + inv.b * y + inv.c  # pixel-edge coordinates
    row = inv.d * x + inv.e * y + inv.f
    rows, cols = z.shape
    out = np.full(np.shape(x), np.nan)
    if method == "nearest":
        c = np.floor(col).astype(np.int64)
        r = np.floor(row).astype(np.int64)
        ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        ok[ok] = valid[r[ok], c[ok]]
        out[ok] = z[r[ok], c[ok]]
        return out
    if method != "bilinear":
        raise ZedmapError(f"resampling must be bilinear or nearest, not {method!r}")
    u = col - 0.5  # cell-centre coordinates
    v = row - 0.5
    c0 = np.floor(u).astype(np.int64)
    r0 = np.floor(v).astype(np.int64)
    fu = u - c0
    fv = v - r0
    acc = np.zeros(np.shape(x))
    wsum = np.zeros(np.shape(x))
    for dr, dc, w in ((0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)),
                      (1, 0, (1 - fu) * fv), (1, 1, fu * fv)):
        r = r0 + dr
        c = c0 + dc
        ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        ok[ok] = valid[r[ok], c[ok]]
        acc[ok] += w[ok] * z[r[ok], c[ok]]
        wsum[ok] += w[ok]
    good = wsum >= 0.5 - 1e-12
    out[good] = acc[good] / wsum[good]
    return out


@dataclass
class _Grid:
    """A raster reduced to what comparisons need (heights NaN where invalid)."""

    z: np.ndarray
    valid: np.ndarray
    transform: Any
    crs: str | None

    @classmethod
    def of(cls, raster: Raster) -> _Grid:
        z, valid = heights_of(raster)
        return cls(z, valid, raster.transform, raster.crs)

    def centres(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.transform
        c = cols + 0.5
        r = rows + 0.5
        return t.a * c + t.b * r + t.c, t.d * c + t.e * r + t.f

    @property
    def cell(self) -> float:
        t = self.transform
        return float(math.sqrt(abs(t.a * t.e - t.b * t.d)))


class _Sampler:
    """Samples the estimate at reference-CRS points, optionally displaced by (dx, dy)."""

    def __init__(self, est: _Grid, ref_crs: str | None, method: str) -> None:
        self.est = est
        self.method = method
        self._tr = None
        if not _same_crs(est.crs, ref_crs):
            if est.crs is None or ref_crs is None:
                raise ZedmapError("one DSM has a CRS and the other has none: cannot compare them")
            from pyproj import Transformer

            self._tr = Transformer.from_crs(ref_crs, est.crs, always_xy=True)

    def __call__(self, x: np.ndarray, y: np.ndarray, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
        """Estimate at reference points (x, y) after moving the estimate by -(dx, dy)."""
        xs, ys = x + dx, y + dy
        if self._tr is not None:
            xs, ys = self._tr.transform(xs, ys)
            xs, ys = np.asarray(xs), np.asarray(ys)
        return sample(self.est.z, self.est.valid, self.est.transform, xs, ys, self.method)


def _mad_cost(sampler: _Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, dx: float, dy: float) -> float:
    """Median absolute deviation of the height difference with the estimate moved by -(dx, dy)."""
    d = sampler(x, y, dx, dy) - zr
    d = d[np.isfinite(d)]
    if d.size < max(50, 0.2 * len(zr)):  # too little overlap left
        return float("inf")
    return float(np.median(np.abs(d - np.median(d))))


def _search_shift(
    sampler: _Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, max_shift: float, cell: float,
    coarse_cells: int = 20_000,
) -> tuple[float, float, int]:
    """Horizontal displacement (dx, dy) of the estimate minimising the MAD of the height
    difference: grid search within ``max_shift`` (coarse grid on a subset of the cells),
    refined by grids of a quarter of the step down to half a cell. Returns (dx, dy, evaluations)."""
    stride = max(1, len(x) // coarse_cells)
    xs, ys, zs = x[::stride], y[::stride], zr[::stride]
    best = (0.0, 0.0)
    step = max(cell, max_shift / 8.0)
    radius = max_shift
    n_eval = 0
    first = True
    while True:
        px, py, pz = (xs, ys, zs) if first else (x, y, zr)
        n = int(math.ceil(radius / step - 1e-9))
        cx, cy = best
        best_cost = _mad_cost(sampler, px, py, pz, cx, cy)
        n_eval += 1
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                dx, dy = cx + i * step, cy + j * step
                if math.hypot(dx, dy) > max_shift + 1e-9 or (i == 0 and j == 0):
                    continue
                c = _mad_cost(sampler, px, py, pz, dx, dy)
                n_eval += 1
                if c < best_cost:
                    best_cost, best = c, (dx, dy)
        first = False
        if step <= cell / 2.0:
            break
        radius = step
        step = max(step / 4.0, cell / 2.0)
    return best[0], best[1], n_eval


def _refine_shift(
    sampler: _Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, dx: float, dy: float, cell: float,
    iterations: int = 15,
) -> tuple[float, float, int]:
    """Gauss-Newton on ``est(x + dx, y + dy) - ref - dz`` with trimmed residuals (|r| <= 3 NMAD)."""
    h = cell / 2.0
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007
        z0 = sampler(x, y, dx, dy)
        gx = (sampler(x, y, dx + h, dy) - sampler(x, y, dx - h, dy)) / (2 * h)
        gy = (sampler(x, y, dx, dy + h) - sampler(x, y, dx, dy - h)) / (2 * h)
        r = z0 - zr
        ok = np.isfinite(r) & np.isfinite(gx) & np.isfinite(gy)
        if ok.sum() < 50:
            break
        r, gx, gy = r[ok], gx[ok], gy[ok]
        med = np.median(r)
        s = max(nmad(r), 1e-6)
        keep = np.abs(r - med) <= 3.0 * s
        if keep.sum() < 50:
            break
        A = np.column_stack([gx[keep], gy[keep], -np.ones(int(keep.sum()))])
        try:
            step = np.linalg.lstsq(A, -(r[keep]), rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        step_xy = np.clip(step[:2], -cell, cell)  # stay in the basin the grid search found
        dx, dy = dx + float(step_xy[0]), dy + float(step_xy[1])
        if math.hypot(*step_xy) < 1e-4 * cell:
            break
    return dx, dy, it


def _refine_shift_all_cells(
    sampler: _Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, dx: float, dy: float, cell: float,
) -> tuple[float, float, int]:
    """The shift refined over every cell, height steps included (soft L1 loss of
    :data:`EDGE_LOSS_CELLS` cells on ``est(x + dx, y + dy) - ref - dz``; metres)."""
    from scipy.optimize import least_squares

    stride = max(1, len(x) // 20_000)
    xs, ys, zs = x[::stride], y[::stride], zr[::stride]
    d0 = sampler(xs, ys, dx, dy) - zs
    ok = np.isfinite(d0)
    if ok.sum() < 100:
        return dx, dy, 0
    xs, ys, zs = xs[ok], ys[ok], zs[ok]

    def fun(q: np.ndarray) -> np.ndarray:
        r = sampler(xs, ys, q[0], q[1]) - zs - q[2]
        return np.where(np.isfinite(r), r, 0.0)

    q0 = np.array([dx, dy, float(np.median(d0[ok]))])
    sol = least_squares(fun, q0, loss="soft_l1", f_scale=EDGE_LOSS_CELLS * cell, method="trf",
                        diff_step=(cell / 4) / np.maximum(np.abs(q0), 1.0), max_nfev=100)
    return float(sol.x[0]), float(sol.x[1]), int(sol.nfev)


class _Similarity2p5:
    """Maps reference cells into the estimate: rotation about z (+ tilts, scale, shift).

    For a reference point (x, y, z) with ``u, v = x - cx, y - cy``:
    ``x' = cx + s (cos a u - sin a v) + dx``, ``y' = cy + s (sin a u + cos a v) + dy``,
    and the estimate is expected at height ``zc + s (z - zc) + dz + tx u + ty v``.
    Parameters ``p = (dx, dy, dz, a, tx, ty, log s)`` (metres, radians).
    """

    def __init__(self, cx: float, cy: float, zc: float) -> None:
        self.cx, self.cy, self.zc = cx, cy, zc

    def moved(self, p: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, ...]:
        """Reference points (x, y, z) where, and how high, the estimate expects them
        (without the vertical shift ``dz``, which the comparison removes as a median)."""
        a, tx, ty, ls = p[3], p[4], p[5], p[6]
        s = math.exp(ls)
        u, v = x - self.cx, y - self.cy
        xe = self.cx + s * (math.cos(a) * u - math.sin(a) * v) + p[0]
        ye = self.cy + s * (math.sin(a) * u + math.cos(a) * v) + p[1]
        return xe, ye, self.zc + s * (z - self.zc) + tx * u + ty * v

    def residual(self, sampler: _Sampler, p: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        xe, ye, pred = self.moved(p, x, y, z)
        return sampler(xe, ye) - (pred + p[2])


def _blurred(grid: _Grid, sigma_cells: float) -> _Grid:
    """The grid smoothed by a Gaussian of ``sigma_cells`` (normalised over the valid cells)."""
    w = ndimage.gaussian_filter(grid.valid.astype(np.float64), sigma_cells, mode="constant")
    zs = ndimage.gaussian_filter(np.where(grid.valid, grid.z, 0.0), sigma_cells, mode="constant")
    ok = w > 0.5
    return _Grid(np.where(ok, zs / np.maximum(w, 1e-12), np.nan), ok, grid.transform, grid.crs)


def _fit_similarity(
    sampler: _Sampler, x: np.ndarray, y: np.ndarray, z: np.ndarray, dx: float, dy: float, dz: float,
    with_scale: bool, cell: float, samples: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    reference: _Grid | None = None,
) -> tuple[np.ndarray, _Similarity2p5, int]:
    """Robust fit of the rotation/tilt/scale/shift that maps the reference onto the estimate
    (reference cells ``x, y, z``; with ``samples``, a last refinement over every one of
    them, height steps included, first on both surfaces smoothed (the ``reference``
    grid the samples come from), then on the surfaces themselves)."""
    from scipy.optimize import least_squares

    model = _Similarity2p5(float(np.mean(x)), float(np.mean(y)), float(np.median(z)))
    p = np.array([dx, dy, dz, 0.0, 0.0, 0.0, 0.0])
    n_fev = 0
    # Coarse-to-fine search of the rotation about z with the shift (the MAD cost has
    # local minima at building edges that a gradient method would stop in).
    stride = max(1, len(x) // 5_000)
    xs0, ys0, zs0 = x[::stride], y[::stride], z[::stride]

    def mad(q: np.ndarray) -> float:
        r = model.residual(sampler, q, xs0, ys0, zs0)
        r = r[np.isfinite(r)]
        if r.size < max(50, 0.2 * len(zs0)):
            return float("inf")
        return float(np.median(np.abs(r - np.median(r))))

    def scan(center: np.ndarray, angles: np.ndarray, shifts: np.ndarray) -> tuple[np.ndarray, float, int]:
        best, cost, n = center, mad(center), 1
        for a in angles:
            for ddx in shifts:
                for ddy in shifts:
                    q = center.copy()
                    q[0] += ddx
                    q[1] += ddy
                    q[3] += math.radians(a)
                    c = mad(q)
                    n += 1
                    if c < cost:
                        best, cost = q, c
        return best, cost, n

    best, _, n = scan(p, np.arange(-3.0, 3.01, 0.5), np.arange(-1.0, 1.01, 0.5))
    n_fev += n
    # Joint finer scans (angle and shift are coupled through the rotation centre).
    for a_half, a_step, s_half, s_step in ((0.5, 0.1, 0.4, 0.1), (0.1, 0.025, 0.1, 0.025)):
        best, _, n = scan(best, np.arange(-a_half, a_half + 1e-9, a_step),
                                  np.arange(-s_half, s_half + 1e-9, s_step))
        n_fev += n
    p = best
    free = [0, 1, 2, 3, 4, 5] + ([6] if with_scale else [])
    stride = max(1, len(x) // 10_000)
    x, y, z = x[::stride], y[::stride], z[::stride]
    for _ in range(2):  # re-trim around the current solution
        r0 = model.residual(sampler, p, x, y, z)
        ok = np.isfinite(r0)
        if ok.sum() < 100:
            break
        s = max(nmad(r0[ok]), cell / 10.0)
        keep = ok & (np.abs(r0 - np.median(r0[ok])) <= 3.0 * s)
        xs, ys, zs = x[keep], y[keep], z[keep]

        def fun(q: np.ndarray, xs=xs, ys=ys, zs=zs, s=s) -> np.ndarray:
            full = p.copy()
            full[free] = q
            r = model.residual(sampler, full, xs, ys, zs)
            return np.where(np.isfinite(r), r, 3.0 * s)

        sol = least_squares(fun, p[free], loss="soft_l1", f_scale=s, method="trf",
                            diff_step=np.array([cell / 4, cell / 4, cell / 4, 1e-4, 1e-5, 1e-5, 1e-5][: len(free)])
                            / np.maximum(np.abs(p[free]), 1.0), max_nfev=200)
        n_fev += int(sol.nfev)
        p[free] = sol.x
    # Last, every cell (edges included) under a soft L1 loss: the trimmed fit above keeps
    # the flat cells, where a horizontal misfit costs little height, and leaves out the
    # height steps, where it costs most (on a nearly flat block it can miss by a cell).
    if samples is None:
        return p, model, n_fev
    stride = max(1, len(samples[0]) // 20_000)
    xs, ys, zs = (a[::stride] for a in samples)
    # Smoothed first (the steps become slopes: a smooth cost a gradient method can follow
    # over several cells), then sharp.
    stages: list[tuple[_Sampler, np.ndarray]] = []
    if reference is not None:
        for sigma in SMOOTH_CELLS:
            est_b = _blurred(sampler.est, sigma)
            smp = _Sampler(est_b, est_b.crs, "bilinear")  # same CRS: the reference was aggregated
            ref_b = _blurred(reference, sigma)
            stages.append((smp, sample(ref_b.z, ref_b.valid, ref_b.transform, xs, ys)))
    stages.append((sampler, zs))
    for smp, zz in stages:
        ok = np.isfinite(model.residual(smp, p, xs, ys, zz))
        if ok.sum() < 100:
            continue
        xo, yo, zo = xs[ok], ys[ok], zz[ok]

        def fun_all(q: np.ndarray, smp=smp, xo=xo, yo=yo, zo=zo) -> np.ndarray:
            full = p.copy()
            full[free] = q
            r = model.residual(smp, full, xo, yo, zo)
            return np.where(np.isfinite(r), r, 0.0)

        sol = least_squares(fun_all, p[free], loss="soft_l1", f_scale=EDGE_LOSS_CELLS * cell, method="trf",
                            diff_step=np.array([cell / 4, cell / 4, cell / 4, 1e-4, 1e-5, 1e-5, 1e-5][: len(free)])
                            / np.maximum(np.abs(p[free]), 1.0), max_nfev=200)
        n_fev += int(sol.nfev)
        p[free] = sol.x
    return p, model, n_fev


def aggregate_max(reference: Raster, cell: float, like: Raster | None = None, surface: str = "auto") -> Raster:
    """The reference on a coarser grid of ``cell`` metres: each cell the *highest*
    reference height inside it (the DSM's own max-per-cell rule), nodata where
    the reference has none. Same CRS; same origin, or, with a north-up ``like``
    raster of ``cell`` metres, cells on ``like``'s lattice (the reference's
    surface samples rasterised there, see :func:`reference_surface` for
    ``surface``, so that a flawless DSM on ``like``'s grid equals the aggregated
    reference cell for cell)."""
    surface = reference_surface(reference, surface)
    lt = like.transform if like is not None else None
    if lt is not None and lt.b == 0 and lt.d == 0 and lt.e == -lt.a and abs(lt.a - cell) < 1e-9:
        from affine import Affine

        t = reference.transform
        rows, cols = reference.data.shape[-2:]
        xs = sorted([t.c, t.c + t.a * cols])
        ys = sorted([t.f, t.f + t.e * rows])
        x0 = lt.c + math.floor((xs[0] - lt.c) / cell) * cell
        y1 = lt.f + math.ceil((ys[1] - lt.f) / cell) * cell
        n_cols = int(math.ceil((xs[1] - x0) / cell - 1e-9))
        n_rows = int(math.ceil((y1 - ys[0]) / cell - 1e-9))
        dst_t = Affine(cell, 0.0, x0, 0.0, -cell, y1)
        z = _reference_on_grid(reference, _grid_of(dst_t, (n_rows, n_cols)), surface=surface)
        return Raster(np.where(np.isfinite(z), z, -9999.0)[None].astype(np.float32), dst_t, reference.crs,
                      -9999.0)
    from affine import Affine
    from rasterio.warp import Resampling, reproject

    z, valid = heights_of(reference)
    t = reference.transform
    rows, cols = z.shape
    width = abs(t.a) * cols
    height = abs(t.e) * rows
    new_cols, new_rows = int(math.ceil(width / cell)), int(math.ceil(height / cell))
    dst_t = Affine(cell, 0.0, t.c, 0.0, -cell, t.f)
    src = np.where(valid, z, np.nan).astype(np.float32)
    dst = np.full((new_rows, new_cols), np.nan, np.float32)
    reproject(src, dst, src_transform=t, src_crs=reference.crs, dst_transform=dst_t, dst_crs=reference.crs,
              src_nodata=np.nan, dst_nodata=np.nan, resampling=Resampling.max)
    return Raster(np.where(np.isfinite(dst), dst, -9999.0)[None].astype(np.float32), dst_t, reference.crs,
                  -9999.0)


def _grid_of(transform: Any, shape: tuple[int, ...]) -> Any:
    """The products' :class:`~zedmap_gis.products.grid.Grid` of a north-up transform and shape."""
    from ..products.grid import Grid

    return Grid(x0=transform.c, y1=transform.f, cell=transform.a, rows=int(shape[-2]), cols=int(shape[-1]))


def reference_surface(reference: Raster, surface: str = "auto") -> str:
    """How a reference's cells stand for its surface: ``"points"`` or ``"columns"``.

    ``"points"``: each cell centre is a surface sample (a DSM interpolated
    from a LiDAR or photogrammetric cloud). ``"columns"``: each cell is a
    flat-topped column over its whole area (a height field made of cells,
    like the simulator's scene), so the highest point of a coarser cell is the
    top of the highest column that overlaps it. ``"auto"`` reads the
    reference's ``ZEDMAP_SURFACE`` tag (written by the simulator) and falls
    back to ``"points"``.
    """
    if surface == "auto":
        surface = str((reference.tags or {}).get(SURFACE_TAG, "points")).lower()
    if surface not in REFERENCE_SURFACES:
        raise ZedmapError(f"reference surface must be one of {', '.join(REFERENCE_SURFACES)}, not {surface!r}")
    return surface


def _sample_offsets(surface: str) -> list[tuple[float, float]]:
    """Where in a reference cell (fractions of a cell from its centre) its surface is
    sampled: the centre for points; the four corners, a hair inside, for columns (a
    column that overlaps a coarser cell has a corner inside it)."""
    if surface == "columns":
        h = 0.5 - COLUMN_INSET
        return [(-h, -h), (-h, h), (h, -h), (h, h)]
    return [(0.0, 0.0)]


def _reference_on_grid(reference: Raster, grid: Any, move: Any = None, surface: str = "points") -> np.ndarray:
    """A fine reference on ``grid`` (a products Grid, same CRS), each cell the highest
    reference surface sample inside it, NaN without one. The samples (x, y, height;
    metres) are the valid reference cell centres for ``surface="points"``, the corners
    of every valid cell's column for ``"columns"`` (see :func:`reference_surface`),
    moved by ``move(x, y, z)`` (the alignment; ``None`` = as is), accumulated by
    :class:`~zedmap_gis.products.dsm.MaxRaster` in row chunks."""
    from ..products.dsm import MaxRaster

    ref = _Grid.of(reference)
    rt = reference.transform
    offsets = _sample_offsets(surface)
    if move is None and rt.b == 0 and rt.d == 0 and rt.a > 0 and rt.e < 0:
        # Unmoved, both north-up: the cells of the reference's columns and rows are
        # monotonic, so the maximum is two reductions over runs of the same cell.
        out = np.full(grid.shape, np.nan)
        zfill = np.where(ref.valid, ref.z, -np.inf)  # once for every sample offset
        for oc, orow in offsets:
            c = np.floor((rt.c + rt.a * (np.arange(ref.z.shape[1]) + 0.5 + oc) - grid.x0) / grid.cell)
            r = np.floor((grid.y1 - (rt.f + rt.e * (np.arange(ref.z.shape[0]) + 0.5 + orow))) / grid.cell)
            c, r = c.astype(np.int64), r.astype(np.int64)
            kc = np.flatnonzero((c >= 0) & (c < grid.cols))
            kr = np.flatnonzero((r >= 0) & (r < grid.rows))
            if not (len(kc) and len(kr)):
                continue
            c, r = c[kc], r[kr]
            cb = np.flatnonzero(np.r_[True, np.diff(c) != 0])
            rb = np.flatnonzero(np.r_[True, np.diff(r) != 0])
            win = np.s_[kr[0]:kr[-1] + 1, kc[0]:kc[-1] + 1]
            z = np.maximum.reduceat(zfill[win], cb, axis=1)
            z = np.maximum.reduceat(z, rb, axis=0)
            z = np.where(np.isfinite(z), z, np.nan)
            ix = np.ix_(r[rb], c[cb])
            out[ix] = np.fmax(out[ix], z)
        return out
    acc = MaxRaster(grid)
    for r0 in range(0, ref.z.shape[0], REFERENCE_CHUNK_ROWS):
        rr, cc = np.nonzero(ref.valid[r0:r0 + REFERENCE_CHUNK_ROWS])
        rr = rr + r0
        z0 = ref.z[rr, cc].astype(np.float64)
        for oc, orow in offsets:
            x, y = ref.centres(rr + orow, cc + oc)
            z = z0
            if move is not None:
                x, y, z = move(x, y, z)
            acc.add(np.column_stack([x, y, z]))
    return acc.result()[0]


def perfect_dsm(reference: Raster, like: Raster, only_valid: bool = True, surface: str = "auto") -> Raster:
    """The reference as a flawless reconstruction would give it on ``like``'s grid.

    The reference's surface samples (x, y, height in metres: its cell centres,
    or the corners of its columns, see :func:`reference_surface` for
    ``surface``); each cell of ``like``'s north-up grid takes the highest sample
    inside it, the DSM's own max-per-cell rule, and stays nodata without one
    (and, with ``only_valid``, where ``like`` has no value, so that both cover
    the same cells). Compared with the reference by :func:`compare_dsm`, it
    gives the floor of that comparison: the error a perfect DSM on this grid
    still shows. It is zero when the reference is aggregated (it then lands on
    ``like``'s lattice by the same rule); it is not when the estimate is
    resampled at the cells of a reference on another lattice, where cells that
    straddle a height step are interpolated across it. Same CRS as ``like``
    (the reference must share it).
    """
    if not _same_crs(reference.crs, like.crs):
        raise ZedmapError("perfect_dsm: the reference and the grid must share a CRS")
    lt = like.transform
    if lt.b != 0 or lt.d != 0 or lt.e != -lt.a:
        raise ZedmapError("perfect_dsm: the grid must be north-up with square cells")
    out = _reference_on_grid(reference, _grid_of(lt, like.data.shape), surface=reference_surface(reference, surface))
    if only_valid:
        out[~heights_of(like)[1]] = np.nan
    nodata = -9999.0
    return Raster(np.where(np.isfinite(out), out, nodata)[None].astype(np.float32), lt, like.crs, nodata)


def compare_dsm(
    estimate: Raster,
    reference: Raster,
    align: str = "vertical",
    resampling: str = "bilinear",
    area: str | Any = "hull",
    max_shift: float = 10.0,
    max_search_cells: int = 50_000,
    chunk_rows: int = 512,
    aggregate_reference: bool = True,
    difference: list[Raster] | None = None,
    cells: str = "auto",
    surface: str = "auto",
) -> dict[str, Any]:
    """Height difference ``estimate - reference`` on the reference grid (metres).

    ``align``: ``none``, ``vertical`` (remove the median offset) or ``xyz``
    (also the horizontal displacement, searched within ``max_shift`` metres
    on at most ``max_search_cells`` reference cells, deterministic stride).
    A reference finer than the estimate (cells under two thirds of the
    estimate's) is first aggregated to the estimate's cell size with the DSM's
    max-per-cell rule (:func:`aggregate_max`; ``aggregate_reference=False``
    compares at the reference's own cells, where every building edge of the
    coarser estimate is spread over several reference cells). ``cells``
    says on which cells the statistics are taken: ``"auto"`` (default) on the
    estimate's own cells whenever the reference was aggregated, else on the
    reference's; ``"reference"`` always on the reference's. On the
    estimate's cells the fine reference is moved by the alignment found and
    rasterised onto the estimate's grid with the max-per-cell rule, so no
    cell is interpolated across a height step and a flawless DSM scores zero;
    on the reference's cells the estimate is resampled (``resampling``) at the
    reference's cell centres. ``surface`` says what the fine reference's
    cells stand for when they are aggregated (:func:`reference_surface`):
    ``"points"``, surface samples at their centres, or ``"columns"``,
    flat-topped columns over their whole area, whose tops count in every
    coarser cell they overlap (the simulator's scene: there it is the exact
    highest point of each cell; with points, a roof that overlaps a cell by
    less than half a reference cell would count as missing from it);
    ``"auto"`` (default) reads the reference's tag.
    The alignment itself is always searched on the reference's cells. When a list is
    given as ``difference``, the aligned height difference (estimate minus
    reference, metres, NaN where not both) on the comparison grid is appended
    to it as a :class:`Raster`.
    ``area`` is the estimate's surveyed area for completeness: ``"hull"``
    (convex hull of its valid cells), ``"extent"`` (its raster extent) or a
    shapely polygon in the estimate's CRS.

    Returns ``offset`` (dx, dy, dz of the estimate relative to the reference,
    metres; zeros for what the alignment did not estimate), ``raw`` and
    ``aligned`` error statistics (see :func:`error_stats`), ``completeness``
    (0 to 1) with its counts, and the settings; on the estimate's cells also
    ``by_step_distance`` (:func:`error_by_step_distance`: the aligned
    differences on cells on a height step of the reference, on the next cells,
    and farther).
    """
    if align not in ALIGN_MODES:
        raise ZedmapError(f"alignment must be one of {', '.join(ALIGN_MODES)}, not {align!r}")
    est = _Grid.of(estimate)
    ref = _Grid.of(reference)
    surface = reference_surface(reference, surface)
    if cells not in ("auto", "reference"):
        raise ZedmapError(f"cells must be auto or reference, not {cells!r}")
    aggregated = False
    fine = reference
    if aggregate_reference and _same_crs(estimate.crs, reference.crs) and ref.cell < est.cell / 1.5:
        reference = aggregate_max(reference, est.cell, like=estimate, surface=surface)
        ref = _Grid.of(reference)
        aggregated = True
    if not est.valid.any():
        raise ZedmapError("the estimated DSM has no valid cells")
    if not ref.valid.any():
        raise ZedmapError("the reference DSM has no valid cells")
    sampler = _Sampler(est, ref.crs, resampling)

    # Estimate's surveyed area on the reference grid.
    from shapely.geometry import box

    if isinstance(area, str):
        if area == "hull":
            poly = hull_polygon(estimate)
        elif area == "extent":
            t = estimate.transform
            rows, cols = est.z.shape
            xs = [t.c, t.c + t.a * cols]
            ys = [t.f, t.f + t.e * rows]
            poly = box(min(xs), min(ys), max(xs), max(ys))
        else:
            raise ZedmapError(f"area must be hull, extent or a polygon, not {area!r}")
    else:
        poly = area
    if sampler._tr is not None:
        import shapely
        from pyproj import Transformer

        back = Transformer.from_crs(est.crs, ref.crs, always_xy=True)
        poly = shapely.transform(poly.segmentize(ref.cell * 10),
                                 lambda xy: np.column_stack(back.transform(xy[:, 0], xy[:, 1])))
    in_area = polygon_mask(poly, ref.transform, ref.z.shape)

    # Sample the estimate at the reference cells (row chunks bound the memory).
    rows, cols = ref.z.shape
    zest = np.full(ref.z.shape, np.nan)
    cc = np.arange(cols)
    for r0 in range(0, rows, chunk_rows):
        r1 = min(rows, r0 + chunk_rows)
        rr, ccg = np.meshgrid(np.arange(r0, r1), cc, indexing="ij")
        x, y = ref.centres(rr, ccg)
        zest[r0:r1] = sampler(x, y)
    both = ref.valid & np.isfinite(zest)
    ref_in = ref.valid & in_area
    n_ref_area = int(ref_in.sum())
    n_both_area = int((both & in_area).sum())
    if not both.any():
        raise ZedmapError("the estimated and reference DSMs do not overlap")
    d_raw = zest[both] - ref.z[both]

    et = estimate.transform
    on_estimate = cells == "auto" and aggregated and et.b == 0 and et.d == 0 and et.e == -et.a
    dx = dy = 0.0
    sim: _Similarity2p5 | None = None
    p_sim = np.zeros(7)
    search: dict[str, Any] = {}
    if align in ("xyz", "rigid", "similarity"):
        ri, ci = np.nonzero(ref.valid & in_area)
        if len(ri) == 0:
            ri, ci = np.nonzero(ref.valid)
        stride = max(1, int(math.ceil(len(ri) / max_search_cells)))
        ri, ci = ri[::stride], ci[::stride]
        x, y = ref.centres(ri, ci)
        cell = max(est.cell, ref.cell)
        # The last refinement over every cell, height steps included, compares cells of the
        # same lattice: only for a reference aggregated onto the estimate's (elsewhere the
        # interpolation across a step shifts it by a phase that all edges of a block share).
        edge_samples = (x, y, ref.z[ri, ci]) if aggregated else None
        dx, dy, n_eval = _search_shift(sampler, x, y, ref.z[ri, ci], float(max_shift), cell)
        gx, gy = dx, dy
        dx, dy, n_gn = _refine_shift(sampler, x, y, ref.z[ri, ci], dx, dy, cell)
        if _mad_cost(sampler, x, y, ref.z[ri, ci], dx, dy) > _mad_cost(sampler, x, y, ref.z[ri, ci], gx, gy):
            dx, dy = gx, gy  # the refinement did not help (flat or noisy surface)
        if align == "xyz" and edge_samples is not None:
            dx, dy, n_all = _refine_shift_all_cells(sampler, *edge_samples, dx, dy, cell)
            n_gn += n_all
        search = {"max_shift": float(max_shift), "cells_used": int(len(ri)), "grid_evaluations": n_eval,
                  "refine_iterations": n_gn,
                  "at_limit": bool(math.hypot(dx, dy) > max_shift - cell)}
        if align in ("rigid", "similarity"):
            d0 = sampler(x, y, dx, dy) - ref.z[ri, ci]
            dz0 = float(np.nanmedian(d0))
            p_sim, sim, n_fev = _fit_similarity(sampler, x, y, ref.z[ri, ci], dx, dy, dz0,
                                                align == "similarity", cell, samples=edge_samples,
                                                reference=ref if aggregated else None)
            search.update(rotation_deg=math.degrees(p_sim[3]), tilt_x=float(p_sim[4]), tilt_y=float(p_sim[5]),
                          scale=math.exp(p_sim[6]), fit_evaluations=n_fev)
            dx, dy = float(p_sim[0]), float(p_sim[1])
    if on_estimate:
        # The statistics on the estimate's own cells: the fine reference, moved by the
        # alignment found, rasterised there with the max-per-cell rule (no interpolation).
        def move(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            if sim is not None:
                return sim.moved(p_sim, x, y, z)
            return x + dx, y + dy, z

        grid = _grid_of(estimate.transform, est.z.shape)
        zr_raw = _reference_on_grid(fine, grid, surface=surface)
        zr = zr_raw if align in ("none", "vertical") else _reference_on_grid(fine, grid, move, surface)
        in_area = polygon_mask(poly, est.transform, est.z.shape)
        d_raw = (est.z - zr_raw)[est.valid & np.isfinite(zr_raw)]
        ref_valid = np.isfinite(zr)
        both_s = est.valid & ref_valid
        if not both_s.any():
            raise ZedmapError("the estimated and reference DSMs do not overlap")
        d_grid = est.z - zr  # NaN where either has no height
        d_shift = d_grid[both_s]
        n_ref_area = int((ref_valid & in_area).sum())
        n_both_area = int((both_s & in_area).sum())
    elif align in ("xyz", "rigid", "similarity"):
        # Re-sample the whole grid with the transform found.
        d_grid = np.full(ref.z.shape, np.nan)
        for r0 in range(0, rows, chunk_rows):
            r1 = min(rows, r0 + chunk_rows)
            rr, ccg = np.meshgrid(np.arange(r0, r1), cc, indexing="ij")
            x, y = ref.centres(rr, ccg)
            if sim is None:
                d_grid[r0:r1] = sampler(x, y, dx, dy) - ref.z[r0:r1]
            else:
                d_grid[r0:r1] = sim.residual(sampler, p_sim, x, y, ref.z[r0:r1]) + p_sim[2]
        both_s = ref.valid & np.isfinite(d_grid)
        d_shift = d_grid[both_s]
    else:
        d_grid = np.where(both, zest - ref.z, np.nan)
        d_shift = d_raw
    dz = float(np.median(d_shift)) if align != "none" else 0.0
    d_aligned = d_shift - dz
    if difference is not None:
        t_out = estimate.transform if on_estimate else reference.transform
        difference.append(Raster((d_grid - dz).astype(np.float32)[None], t_out, reference.crs, float("nan")))
    out: dict[str, Any] = {
        "align": align,
        "resampling": resampling,
        "offset": {"dx": dx, "dy": dy, "dz": dz},
        "offset_convention": "estimate minus reference (m); aligned = estimate moved by -offset",
        "raw": error_stats(d_raw),
        "aligned": error_stats(d_aligned),
        "completeness": n_both_area / n_ref_area if n_ref_area else float("nan"),
        "n_reference_in_area": n_ref_area,
        "n_both_in_area": n_both_area,
        "n_compared": int(d_raw.size),
        "reference_cell": ref.cell,
        "estimate_cell": est.cell,
        "reference_aggregated": aggregated,
        "reference_surface": surface,
        "cells": "estimate" if on_estimate else "reference",
        "area": "convex hull of the estimate's valid cells" if isinstance(area, str) and area == "hull"
        else ("estimate's raster extent" if isinstance(area, str) else "given polygon"),
    }
    if search:
        out["search"] = search
    if on_estimate:
        out["by_step_distance"] = error_by_step_distance(d_grid - dz, zr)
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


STEP_BANDS = ((0.0, 0.5, "on a step"), (0.5, 1.5, "next cell"), (1.5, math.inf, "farther"))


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


__all__ = [
    "ALIGN_MODES",
    "AREA_MODES",
    "NMAD_FACTOR",
    "area_mask",
    "compare_dsm",
    "dsm_quality",
    "error_by_step_distance",
    "error_stats",
    "heights_of",
    "hull_mask",
    "hull_polygon",
    "local_std",
    "nmad",
    "polygon_mask",
    "sample",
    "step_distance",
]
