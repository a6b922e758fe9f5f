"""Reference DSMs on the estimate's grid: what a reference's cells stand for, and the
reference rasterised onto a coarser grid with the DSM's own max-per-cell rule.

A reference finer than the estimate is aggregated onto the estimate's lattice,
its cells taken as surface samples at their centres or, for a height field of
flat-topped columns such as the simulator's scene, as columns that count in
every cell they overlap (:func:`reference_surface`). Heights are metres, in
the reference's CRS.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from affine import Affine

from ..errors import ZedmapError
from ..model import Raster
from .heights import Heights, heights_of, same_crs

if TYPE_CHECKING:
    from ..products.grid import Grid

#: Rows of a fine reference rasterised at a time (bounds the memory of its samples).
REFERENCE_CHUNK_ROWS = 4096
#: How a reference's cells stand for its surface (see reference_surface), and its raster tag.
REFERENCE_SURFACES = ("points", "columns")
SURFACE_TAG = "ZEDMAP_SURFACE"
#: A column's corners are sampled this fraction of a cell inside it (so that a corner on a
#: coarser cell's edge falls in the cell the column overlaps, not in its neighbour).
COLUMN_INSET = 1e-6

#: Moves reference samples (x, y, z; metres) by an alignment.
Move = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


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


def reference_on_grid(reference: Raster, grid: Grid, move: Move | None = None, surface: str = "points") -> np.ndarray:
    """A fine reference on ``grid`` (a products Grid, same CRS), each cell the highest
    reference surface sample inside it, NaN without one. The samples (x, y, height;
    metres) are the valid reference cell centres for ``surface="points"``, the corners
    of every valid cell's column for ``"columns"`` (see :func:`reference_surface`),
    moved by ``move(x, y, z)`` (the alignment; ``None`` = as is), accumulated by
    :class:`~zedmap_gis.products.dsm.MaxRaster` in row chunks."""
    from ..products.dsm import MaxRaster

    ref = Heights.of(reference)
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
        from ..products.grid import Grid

        t = reference.transform
        rows, cols = reference.data.shape[-2:]
        xs = sorted([t.c, t.c + t.a * cols])
        ys = sorted([t.f, t.f + t.e * rows])
        x0 = lt.c + math.floor((xs[0] - lt.c) / cell) * cell
        y1 = lt.f + math.ceil((ys[1] - lt.f) / cell) * cell
        n_cols = int(math.ceil((xs[1] - x0) / cell - 1e-9))
        n_rows = int(math.ceil((y1 - ys[0]) / cell - 1e-9))
        dst_t = Affine(cell, 0.0, x0, 0.0, -cell, y1)
        z = reference_on_grid(reference, Grid.from_transform(dst_t, (n_rows, n_cols)), surface=surface)
        return Raster(np.where(np.isfinite(z), z, -9999.0)[None].astype(np.float32), dst_t, reference.crs,
                      -9999.0)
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


def perfect_dsm(reference: Raster, like: Raster, only_valid: bool = True, surface: str = "auto") -> Raster:
    """The reference as a flawless reconstruction would give it on ``like``'s grid.

    The reference's surface samples (x, y, height in metres: its cell centres,
    or the corners of its columns, see :func:`reference_surface` for
    ``surface``); each cell of ``like``'s north-up grid takes the highest sample
    inside it, the DSM's own max-per-cell rule, and stays nodata without one
    (and, with ``only_valid``, where ``like`` has no value, so that both cover
    the same cells). Compared with the reference by :func:`~zedmap_gis.metrics.compare_dsm`, it
    gives the floor of that comparison: the error a perfect DSM on this grid
    still shows. It is zero when the reference is aggregated (it then lands on
    ``like``'s lattice by the same rule); it is not when the estimate is
    resampled at the cells of a reference on another lattice, where cells that
    straddle a height step are interpolated across it. Same CRS as ``like``
    (the reference must share it).
    """
    if not same_crs(reference.crs, like.crs):
        raise ZedmapError("perfect_dsm: the reference and the grid must share a CRS")
    lt = like.transform
    if lt.b != 0 or lt.d != 0 or lt.e != -lt.a:
        raise ZedmapError("perfect_dsm: the grid must be north-up with square cells")
    from ..products.grid import Grid

    grid = Grid.from_transform(lt, like.data.shape)
    out = reference_on_grid(reference, grid, surface=reference_surface(reference, surface))
    if only_valid:
        out[~heights_of(like)[1]] = np.nan
    nodata = -9999.0
    return Raster(np.where(np.isfinite(out), out, nodata)[None].astype(np.float32), lt, like.crs, nodata)

