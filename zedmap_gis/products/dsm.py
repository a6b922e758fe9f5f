"""The DSM: the maximum fused elevation per grid cell (the paper's H), and a count raster.

Input points are in **CRS metres** (local project frame + origin, float64);
heights are CRS heights (metres). A cell with no point stays nodata: nothing
is interpolated or filled. ``dsm_count`` holds the number of fused points
that fell in each cell (0 exactly where the DSM is nodata).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

from ..model import Raster
from .grid import MAX_CELLS, Grid, nice_cell

#: Nodata value of ``dsm.tif`` (float32 metres).
DSM_NODATA = -9999.0


def working_gsd(gsds: Iterable[float]) -> float:
    """Working ground sampling distance (metres per pixel): the median of the depth maps' GSDs.

    Each depth map's GSD is its median valid depth (local metres, i.e. model
    depth x georef scale) divided by the processing camera's fx; NaNs are ignored.
    """
    arr = np.array([g for g in gsds if g is not None and math.isfinite(g) and g > 0], dtype=float)
    return float(np.median(arr)) if arr.size else float("nan")


def choose_cell(
    requested: float, gsd: float, voxel: float | None = None, gsd_factor: float = 2.0
) -> tuple[float, str]:
    """DSM cell size (metres) and where it came from.

    ``requested`` > 0 wins (``"config"``). Otherwise ``gsd_factor`` x the
    working ``gsd``, at least 1.1 voxels (so that every cell of an observed
    surface holds a fused point), rounded to two significant digits
    (``"auto"``). Without either, 0.1 m (``"default"``).
    """
    if requested and requested > 0:
        return float(requested), "config"
    cands = []
    if gsd and math.isfinite(gsd) and gsd > 0:
        cands.append(gsd_factor * gsd)
    if voxel and math.isfinite(voxel) and voxel > 0:
        cands.append(1.1 * voxel)
    if not cands:
        return 0.1, "default"
    return nice_cell(max(cands)), "auto"


class IsolatedPoints:
    """Finds stray fused points far from the mapped area, over a cloud seen in chunks.

    CRS points (N, 3+) are counted in ``bin_m`` x ``bin_m`` bins (aligned on
    multiples of ``bin_m``); a point is *kept* when its bin holds at least
    ``min_points``. Stray points would otherwise blow the grid up; the
    mapped area keeps every point. Memory: one entry per occupied bin.
    """

    def __init__(self, bin_m: float, min_points: int = 5) -> None:
        self.bin_m = float(bin_m)
        self.min_points = int(min_points)
        self._keys = np.zeros(0, np.int64)
        self._counts = np.zeros(0, np.int64)
        self._lo = np.zeros((0, 2))
        self._hi = np.zeros((0, 2))

    def _key(self, pts: np.ndarray) -> np.ndarray:
        ij = np.floor(np.asarray(pts, dtype=np.float64)[:, :2] / self.bin_m).astype(np.int64)
        return (ij[:, 0] << 32) + (ij[:, 1] + (1 << 31))

    def add(self, points_crs: np.ndarray) -> None:
        """Count a chunk of CRS points (metres)."""
        if len(points_crs) == 0:
            return
        xy = np.asarray(points_crs, dtype=np.float64)[:, :2]
        keys = np.concatenate([self._key(xy), self._keys])
        counts = np.concatenate([np.ones(len(xy), np.int64), self._counts])
        lo = np.concatenate([xy, self._lo])
        hi = np.concatenate([xy, self._hi])
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        start = np.r_[0, np.nonzero(keys[1:] != keys[:-1])[0] + 1]
        self._keys = keys[start]
        self._counts = np.add.reduceat(counts[order], start)
        self._lo = np.minimum.reduceat(lo[order], start, axis=0)
        self._hi = np.maximum.reduceat(hi[order], start, axis=0)

    def keep(self, points_crs: np.ndarray) -> np.ndarray:
        """Mask (N,) of the points in well-populated bins (every point must have been added)."""
        if len(points_crs) == 0:
            return np.zeros(0, bool)
        pos = np.searchsorted(self._keys, self._key(points_crs))
        pos = np.minimum(pos, len(self._keys) - 1)
        return self._counts[pos] >= self.min_points

    def kept_bounds(self) -> np.ndarray | None:
        """(2, 2) CRS xy min / max of the kept points, ``None`` when none is kept."""
        ok = self._counts >= self.min_points
        if not ok.any():
            return None
        return np.array([self._lo[ok].min(axis=0), self._hi[ok].max(axis=0)])


class MaxRaster:
    """Maximum height and point count per cell of ``grid``, accumulated over chunks of CRS points."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self._H = np.full(grid.rows * grid.cols, -np.inf)
        self._count = np.zeros(grid.rows * grid.cols, np.int64)

    def add(self, points_crs: np.ndarray) -> None:
        """Add CRS points (N, 3) metres; points outside the grid are ignored."""
        pts = np.asarray(points_crs, dtype=np.float64)
        if len(pts) == 0:
            return
        row, col, inside = self.grid.index(pts)
        flat = (row * self.grid.cols + col)[inside]
        np.maximum.at(self._H, flat, pts[inside, 2])
        self._count += np.bincount(flat, minlength=self._H.size)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """``(H, count)``: (rows, cols) float64 CRS heights (NaN where no point) and int64 counts."""
        H = np.where(np.isfinite(self._H), self._H, np.nan)
        return H.reshape(self.grid.shape), self._count.reshape(self.grid.shape).copy()


def rasterize_max(points_crs: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Maximum height and point count per cell of CRS points (N, 3).

    Returns ``(H, count)``: ``H`` (rows, cols) float64 CRS heights, NaN where
    no point fell; ``count`` (rows, cols) int64.
    """
    acc = MaxRaster(grid)
    acc.add(points_crs)
    return acc.result()


def build_grid(points_crs: np.ndarray, cell: float, warn: Callable[[str], None] | None = None) -> Grid:
    """Aligned grid around CRS points; coarsened (with a warning) beyond :data:`MAX_CELLS`."""
    grid = Grid.around(points_crs, cell)
    while grid.rows * grid.cols > MAX_CELLS:
        cell = nice_cell(cell * 1.5)
        grid = Grid.around(points_crs, cell)
        if warn is not None:
            warn(f"DSM grid too large: coarsened to {cell:g} m cells")
    return grid


def fill_gaps(H: np.ndarray, cell: float, fill_m: float) -> np.ndarray:
    """``H`` with its enclosed gaps filled; returns the mask of the filled cells.

    A gap is a nodata cell that a morphological closing of the valid cells with a
    disc of radius ``fill_m`` metres covers (holes and notches up to about twice that
    wide: low-texture roofs, water, shadows that stereo leaves empty), so the
    mapped area's outer border does not grow. Its height is interpolated from the
    surrounding cells by GDAL's inverse-distance fill (``rasterio.fill.fillnodata``).
    ``H`` (rows, cols) metres with NaN for nodata, changed in place.
    """
    from rasterio.fill import fillnodata
    from scipy import ndimage

    valid = np.isfinite(H)
    r = int(round(fill_m / cell)) if cell > 0 else 0
    if r < 1 or valid.all() or not valid.any():
        return np.zeros_like(valid)
    # Closing = dilation then erosion by the disc, both from Euclidean distance transforms
    # (linear in the cells, whatever the radius); the pad keeps the grid's border uneaten.
    grown = ndimage.distance_transform_edt(~np.pad(valid, r + 1)) <= r
    closed = (ndimage.distance_transform_edt(grown) > r)[r + 1:-r - 1, r + 1:-r - 1]
    gaps = closed & ~valid
    if not gaps.any():
        return gaps
    filled = fillnodata(np.where(valid, H, 0.0).astype(np.float32), mask=valid.astype(np.uint8),
                        max_search_distance=float(2 * r + 1))
    gaps &= np.isfinite(filled)
    H[gaps] = filled[gaps]
    return gaps


def dsm_rasters(
    H: np.ndarray, count: np.ndarray, grid: Grid, crs: str | None, tags: dict[str, str]
) -> tuple[Raster, Raster]:
    """``dsm`` (float32, nodata :data:`DSM_NODATA`) and ``dsm_count`` (uint16) rasters."""
    data = np.where(np.isfinite(H), H, DSM_NODATA).astype(np.float32)[None]
    cnt = np.clip(count, 0, np.iinfo(np.uint16).max).astype(np.uint16)[None]
    dsm_tags = {**tags, "ZEDMAP_PRODUCT": "DSM: maximum fused elevation per cell (m)",
                "ZEDMAP_CELL_M": f"{grid.cell:g}"}
    count_tags = {**tags, "ZEDMAP_PRODUCT": "number of fused points per DSM cell (0 = not observed or gap filled)",
                  "ZEDMAP_CELL_M": f"{grid.cell:g}"}
    dsm = Raster(data=data, transform=grid.transform, crs=crs, nodata=DSM_NODATA,
                 band_names=("elevation",), tags=dsm_tags)
    cnt_r = Raster(data=cnt, transform=grid.transform, crs=crs, nodata=None,
                   band_names=("points",), tags=count_tags)
    return dsm, cnt_r
