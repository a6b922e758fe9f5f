"""A DSM's heights: its valid cells, and its heights sampled at CRS points.

Heights are metres; a cell is *valid* when its value is finite and differs
from the raster's ``nodata``. The transforms are any affine pixel-corner
transforms (rasterio convention), not only north-up ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from ..errors import ZedmapError
from ..model import Raster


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


def same_crs(a: str | None, b: str | None) -> bool:
    """Whether two CRS strings name the same CRS (two missing ones count as the same)."""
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
class Heights:
    """A raster reduced to what comparisons need: heights ``z`` (metres, NaN where
    invalid), the ``valid`` mask, the affine ``transform`` and the ``crs``."""

    z: np.ndarray
    valid: np.ndarray
    transform: Any
    crs: str | None

    @classmethod
    def of(cls, raster: Raster) -> Heights:
        z, valid = heights_of(raster)
        return cls(z, valid, raster.transform, raster.crs)

    def centres(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CRS x, y of the centres of cells (rows, cols) (fractional indices allowed)."""
        t = self.transform
        c = cols + 0.5
        r = rows + 0.5
        return t.a * c + t.b * r + t.c, t.d * c + t.e * r + t.f

    @property
    def cell(self) -> float:
        """Cell size (metres; the square root of the cell area)."""
        t = self.transform
        return float(math.sqrt(abs(t.a * t.e - t.b * t.d)))

    def blurred(self, sigma_cells: float) -> Heights:
        """The heights smoothed by a Gaussian of ``sigma_cells`` (normalised over the valid cells)."""
        w = ndimage.gaussian_filter(self.valid.astype(np.float64), sigma_cells, mode="constant")
        zs = ndimage.gaussian_filter(np.where(self.valid, self.z, 0.0), sigma_cells, mode="constant")
        ok = w > 0.5
        return Heights(np.where(ok, zs / np.maximum(w, 1e-12), np.nan), ok, self.transform, self.crs)


class Sampler:
    """Samples the estimate at reference-CRS points, optionally displaced by (dx, dy)."""

    def __init__(self, est: Heights, ref_crs: str | None, method: str) -> None:
        self.est = est
        self.method = method
        #: pyproj transformer from the reference's CRS to the estimate's (None: same CRS).
        self.transformer = None
        if not same_crs(est.crs, ref_crs):
            if est.crs is None or ref_crs is None:
                raise ZedmapError("one DSM has a CRS and the other has none: cannot compare them")
            from pyproj import Transformer

            self.transformer = Transformer.from_crs(ref_crs, est.crs, always_xy=True)

    def __call__(self, x: np.ndarray, y: np.ndarray, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
        """Estimate at reference points (x, y) after moving the estimate by -(dx, dy)."""
        xs, ys = x + dx, y + dy
        if self.transformer is not None:
            xs, ys = self.transformer.transform(xs, ys)
            xs, ys = np.asarray(xs), np.asarray(ys)
        return sample(self.est.z, self.est.valid, self.est.transform, xs, ys, self.method)
