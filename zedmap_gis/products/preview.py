"""Live previews for ``zedmap watch``: a coarse DSM and ortho from the fuser's snapshot.

Previews are cheap on purpose: the cloud is georeferenced with the current
similarity, rasterised at twice the final cell size (max height per cell),
and the preview ortho takes each cell's colour from its highest point (no
visibility test, no depth maps read). In a run, a :class:`PreviewMosaic`
keeps the drawing of the points the fuser has released (they never change)
from one preview to the next, so each preview costs the live part of the
cloud, not the whole flight. ``preview_dsm.tif`` and
``preview_ortho.tif`` are written atomically (temporary file, then rename),
so a viewer such as QGIS never reads a half-written file and can simply
reload them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..georef import Similarity
from ..io import write_cog
from ..model import CloudChunks, LocalFrame, PointCloud, Products, Raster
from .dsm import choose_cell, dsm_rasters
from .grid import Grid

PREVIEW_FILES = ("preview_dsm.tif", "preview_ortho.tif")

#: Largest preview canvas (cells; about 20 bytes each): a stray point far away fails the
#: preview (the run logs it and goes on) instead of filling the memory.
PREVIEW_MAX_CELLS = 50_000_000


def preview_cell(cloud: PointCloud | CloudChunks, georef: Similarity, config: Any = None,
                 factor: float = 2.0) -> float:
    """Preview cell size (metres): ``factor`` x the final DSM cell the products would use."""
    from . import _config_cell

    info = cloud.info or {}
    gsd = float(info.get("gsd_first_map") or float("nan")) * georef.s
    vox = info.get("voxel_size")
    cell, _ = choose_cell(_config_cell(config), gsd, float(vox) * georef.s if vox else None)
    return cell * factor


class _Canvas:
    """Max height, point count and the top point's colour per cell, on cells aligned to multiples of
    ``cell`` (CRS metres), growing as points arrive outside it. Row 0 is the northern edge."""

    def __init__(self, cell: float) -> None:
        self.cell = float(cell)
        self.i0 = self.j1 = 0  # global column of column 0; global row above row 0
        self.H = np.full((0, 0), -np.inf)
        self.count = np.zeros((0, 0), np.int64)
        self.rgb = np.zeros((0, 0, 3), np.uint8)
        self.lo, self.hi = np.full(2, np.inf), np.full(2, -np.inf)  # CRS xy bounds of the points

    def copy(self) -> _Canvas:
        out = _Canvas(self.cell)
        out.i0, out.j1 = self.i0, self.j1
        out.H, out.count, out.rgb = self.H.copy(), self.count.copy(), self.rgb.copy()
        out.lo, out.hi = self.lo.copy(), self.hi.copy()
        return out

    def _cover(self, gi: np.ndarray, gj: np.ndarray) -> None:
        """Grow to hold global columns ``gi`` and rows ``gj`` plus a one-cell border."""
        rows, cols = self.H.shape
        i_lo, i_hi = int(gi.min()) - 1, int(gi.max()) + 1
        j_lo, j_hi = int(gj.min()) - 1, int(gj.max()) + 1
        if rows and cols and i_lo >= self.i0 and i_hi < self.i0 + cols and j_hi < self.j1 and j_lo >= self.j1 - rows:
            return
        margin = 32
        if rows and cols:
            i_lo, i_hi = min(i_lo, self.i0), max(i_hi, self.i0 + cols - 1)
            j_lo, j_hi = min(j_lo, self.j1 - rows), max(j_hi, self.j1 - 1)
        i0, j1 = i_lo - margin, j_hi + 1 + margin
        new_cols, new_rows = i_hi + margin - i0 + 1, j1 - (j_lo - margin)
        if new_rows * new_cols > PREVIEW_MAX_CELLS:
            raise ValueError(f"preview grid too large ({new_rows} x {new_cols} cells of {self.cell:g} m)")
        H = np.full((new_rows, new_cols), -np.inf)
        count = np.zeros((new_rows, new_cols), np.int64)
        rgb = np.zeros((new_rows, new_cols, 3), np.uint8)
        if rows and cols:
            r, c = j1 - self.j1, self.i0 - i0
            H[r:r + rows, c:c + cols] = self.H
            count[r:r + rows, c:c + cols] = self.count
            rgb[r:r + rows, c:c + cols] = self.rgb
        self.i0, self.j1, self.H, self.count, self.rgb = i0, j1, H, count, rgb

    def add(self, pts: np.ndarray, colors: np.ndarray | None) -> None:
        """Add CRS points (N, 3) metres with RGB (N, 3) uint8 (or ``None``: grey)."""
        if len(pts) == 0:
            return
        self.lo = np.minimum(self.lo, pts[:, :2].min(axis=0))
        self.hi = np.maximum(self.hi, pts[:, :2].max(axis=0))
        gi = np.floor(pts[:, 0] / self.cell).astype(np.int64)
        gj = np.floor(pts[:, 1] / self.cell).astype(np.int64)
        self._cover(gi, gj)
        cols = self.H.shape[1]
        flat = (self.j1 - 1 - gj) * cols + (gi - self.i0)
        z = pts[:, 2]
        H, count, rgb = self.H.reshape(-1), self.count.reshape(-1), self.rgb.reshape(-1, 3)
        count += np.bincount(flat, minlength=H.size)
        # Max per cell with an unbuffered ufunc (no sort, see docs/tuning.md#products); a cell's
        # colour is its top point's (on a tie with an earlier chunk, this chunk's; between tied
        # points of one chunk, any one of them).
        np.maximum.at(H, flat, z)
        top = z >= H[flat]
        if colors is None or len(colors) != len(pts):
            rgb[flat[top]] = 128
        else:
            rgb[flat[top]] = np.asarray(colors)[top]

    def render(self) -> tuple[Grid, np.ndarray, np.ndarray, np.ndarray]:
        """The grid around the points (one-cell border) and its H (NaN where empty), count, RGBA."""
        grid = Grid.around(np.array([self.lo, self.hi]), self.cell)
        c0 = int(round(grid.x0 / self.cell)) - self.i0
        r0 = self.j1 - int(round(grid.y1 / self.cell))
        win = (slice(r0, r0 + grid.rows), slice(c0, c0 + grid.cols))
        H = self.H[win]
        seen = np.isfinite(H)
        rgba = np.zeros((4, grid.rows, grid.cols), np.uint8)
        rgba[:3] = np.moveaxis(self.rgb[win], -1, 0)
        rgba[:3, ~seen] = 0
        rgba[3][seen] = 255
        return grid, np.where(seen, H, np.nan), self.count[win], rgba


class PreviewMosaic:
    """The live preview, kept between calls so that each call draws only what is new.

    The chunks of a :class:`~zedmap_gis.model.CloudChunks` that are
    *settled* (released by the fuser; they never change) are drawn once, with
    the georeferencing of that moment; later calls add the new settled chunks
    and redraw only the live part. Everything is redrawn when the
    georeferencing has moved a settled point by more than half a preview cell
    since, when the cell size changes, or for another cloud. A
    :class:`~zedmap_gis.model.PointCloud` is drawn whole every time.
    """

    def __init__(self) -> None:
        self._canvas: _Canvas | None = None
        self._lineage: str | None = None
        self._seen = 0
        self._georef: Similarity | None = None
        self._mlo = np.full(3, np.inf)  # model-frame bounds of the settled chunks drawn
        self._mhi = np.full(3, -np.inf)
        self.redraws = 0

    def _moved(self, georef: Similarity, cell: float) -> bool:
        """Whether ``georef`` puts a corner of the drawn settled chunks' box more than half a
        cell (horizontally) from where the drawing put it."""
        if self._georef is None or not np.isfinite(self._mlo).all():
            return False
        lo, hi = self._mlo, self._mhi
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        shift = np.abs(georef.apply(corners) - self._georef.apply(corners))[:, :2].max()
        return bool(shift > 0.5 * cell)

    def build(self, cloud: PointCloud | CloudChunks, georef: Similarity | None, local_frame: LocalFrame,
              config: Any = None) -> Products:
        """Preview products (``preview=True``): coarse DSM and highest-point-colour ortho on one grid."""
        from . import frame_tags

        georef = georef or Similarity()
        products = Products(frame=local_frame, preview=True)
        if len(cloud) == 0:
            return products
        cell = preview_cell(cloud, georef, config)

        # Model frame -> CRS in one similarity (the georeferencing, then the local frame's
        # origin); a preview needs neither the normals nor the local-frame copy.
        to_crs = Similarity(georef.s, georef.R, np.asarray(georef.t, dtype=float) + local_frame.origin)

        def draw(canvas: _Canvas, chunk: PointCloud) -> None:
            canvas.add(to_crs.apply(chunk.points), chunk.colors)

        chunked = isinstance(cloud, CloudChunks)
        settled = cloud.settled if chunked else 0
        if (self._canvas is None or self._canvas.cell != cell or not chunked or cloud.lineage != self._lineage
                or settled < self._seen or self._moved(georef, cell)):
            self._canvas, self._seen = _Canvas(cell), 0
            self._mlo, self._mhi = np.full(3, np.inf), np.full(3, -np.inf)
            self._lineage = cloud.lineage if chunked else None
            self._georef = georef
            self.redraws += 1
        for i in range(self._seen, settled):
            chunk = cloud.chunk(i)
            draw(self._canvas, chunk)
            self._mlo = np.minimum(self._mlo, chunk.points.min(axis=0))
            self._mhi = np.maximum(self._mhi, chunk.points.max(axis=0))
        self._seen = settled
        canvas = self._canvas
        live = range(settled, cloud.chunk_count) if chunked else None
        if live is None or len(live):
            canvas = canvas.copy()
            for chunk in (cloud.chunk(i) for i in live) if live is not None else [cloud]:
                draw(canvas, chunk)
        grid, H, count, rgba = canvas.render()
        tags = {**frame_tags(local_frame), "ZEDMAP_PREVIEW": "live preview (coarse, rewritten while mapping)"}
        crs = local_frame.crs if local_frame.georeferenced else None
        products.dsm, _ = dsm_rasters(H, count, grid, crs, tags)
        products.ortho = Raster(data=rgba, transform=grid.transform, crs=crs, nodata=None,
                                band_names=("red", "green", "blue", "alpha"),
                                tags={**tags, "ZEDMAP_PRODUCT": "preview ortho (colour of the highest point)"})
        products.report = {"preview": {"cell_m": cell, "points": len(cloud), **grid.to_dict()}}
        return products


def build_preview(
    cloud: PointCloud | CloudChunks, georef: Similarity | None, local_frame: LocalFrame, config: Any = None
) -> Products:
    """Preview products (``preview=True``): coarse DSM and highest-point-colour ortho on one grid,
    drawn from scratch (:class:`PreviewMosaic` keeps them between calls)."""
    return PreviewMosaic().build(cloud, georef, local_frame, config)


def write_previews(
    out_dir: str | Path,
    cloud: PointCloud | CloudChunks,
    georef: Similarity | None,
    local_frame: LocalFrame | None,
    config: Any = None,
    mosaic: PreviewMosaic | None = None,
) -> list[Path]:
    """Build and write ``preview_dsm.tif`` and ``preview_ortho.tif`` under ``out_dir`` (atomically);
    with a ``mosaic`` kept by the caller, only what changed since its last call is drawn."""
    if local_frame is None:
        local_frame = LocalFrame(crs=None, origin=np.zeros(3), georeferenced=False, metric=False)
    products = (mosaic or PreviewMosaic()).build(cloud, georef, local_frame, config)
    out = Path(out_dir)
    written = []
    if products.dsm is not None:
        written.append(write_cog(out / PREVIEW_FILES[0], products.dsm))
    if products.ortho is not None:
        written.append(write_cog(out / PREVIEW_FILES[1], products.ortho))
    return written
