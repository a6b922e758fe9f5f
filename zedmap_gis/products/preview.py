"""Live previews for ``zedmap watch``: a coarse DSM and ortho from the fuser's snapshot.

Previews are cheap on purpose: the cloud is georeferenced with the current
similarity, rasterised at twice the final cell size (max height per cell),
and the preview ortho takes each cell's colour from its highest point (no
visibility test, no depth maps read). ``preview_dsm.tif`` and
``preview_ortho.tif`` are written atomically (temporary file, then rename),
so a viewer such as QGIS never reads a half-written file and can simply
reload them.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..georef import Similarity
from ..io import write_cog
from ..model import CloudChunks, LocalFrame, PointCloud, Products, Raster, cloud_chunks
from .dsm import MaxRaster, build_grid, choose_cell, dsm_rasters

PREVIEW_FILES = ("preview_dsm.tif", "preview_ortho.tif")


def preview_cell(cloud: PointCloud | CloudChunks, georef: Similarity, config: Any = None,
                 factor: float = 2.0) -> float:
    """Preview cell size (metres): ``factor`` x the final DSM cell the products would use."""
    from . import _config_cell

    info = cloud.info or {}
    gsd = float(info.get("gsd_first_map") or float("nan")) * georef.s
    vox = info.get("voxel_size")
    cell, _ = choose_cell(_config_cell(config), gsd, float(vox) * georef.s if vox else None)
    return cell * factor


def build_preview(
    cloud: PointCloud | CloudChunks, georef: Similarity | None, local_frame: LocalFrame, config: Any = None
) -> Products:
    """Preview products (``preview=True``): coarse DSM and highest-point-colour ortho on one grid.

    The cloud (model frame) is read chunk by chunk, twice: for the grid's
    extent, then for the heights and colours."""
    from . import cloud_to_local, frame_tags

    georef = georef or Similarity()
    products = Products(frame=local_frame, preview=True)
    if len(cloud) == 0:
        return products

    def crs_chunks() -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
        for chunk in cloud_chunks(cloud):
            local = cloud_to_local(chunk, georef)
            yield local_frame.to_crs(local.points), local.colors

    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for pts, _ in crs_chunks():
        lo, hi = np.minimum(lo, pts[:, :2].min(axis=0)), np.maximum(hi, pts[:, :2].max(axis=0))
    cell = preview_cell(cloud, georef, config)
    grid = build_grid(np.array([lo, hi]), cell)
    raster = MaxRaster(grid)
    top = np.full(grid.rows * grid.cols, -np.inf)  # height of the point whose colour a cell shows
    rgb = np.zeros((grid.rows * grid.cols, 3), np.uint8)
    for pts, colors in crs_chunks():
        raster.add(pts)
        if colors is None or len(colors) != len(pts):
            continue
        flat, inside = raster.cells(pts)
        z = pts[inside, 2]
        order = np.lexsort((z, flat))
        fs = flat[order]
        last = np.r_[fs[1:] != fs[:-1], True]
        cells, zmax = fs[last], z[order][last]
        higher = zmax >= top[cells]  # ties go to the later point, as within a chunk
        top[cells[higher]] = zmax[higher]
        rgb[cells[higher]] = np.asarray(colors)[inside][order][last][higher]
    H, count = raster.result()
    tags = {**frame_tags(local_frame), "ZEDMAP_PREVIEW": "live preview (coarse, rewritten while mapping)"}
    crs = local_frame.crs if local_frame.georeferenced else None
    products.dsm, _ = dsm_rasters(H, count, grid, crs, tags)
    rgba = np.zeros((4, grid.rows, grid.cols), np.uint8)
    seen = np.isfinite(top)
    for b in range(3):
        rgba[b].ravel()[seen] = rgb[seen, b]
    rgba[3].ravel()[seen] = 255
    products.ortho = Raster(data=rgba, transform=grid.transform, crs=crs, nodata=None,
                            band_names=("red", "green", "blue", "alpha"),
                            tags={**tags, "ZEDMAP_PRODUCT": "preview ortho (colour of the highest point)"})
    products.report = {"preview": {"cell_m": cell, "points": len(cloud), **grid.to_dict()}}
    return products


def write_previews(
    out_dir: str | Path,
    cloud: PointCloud | CloudChunks,
    georef: Similarity | None,
    local_frame: LocalFrame | None,
    config: Any = None,
) -> list[Path]:
    """Build and write ``preview_dsm.tif`` and ``preview_ortho.tif`` under ``out_dir`` (atomically)."""
    if local_frame is None:
        local_frame = LocalFrame(crs=None, origin=np.zeros(3), georeferenced=False, metric=False)
    products = build_preview(cloud, georef, local_frame, config)
    out = Path(out_dir)
    written = []
    if products.dsm is not None:
        written.append(write_cog(out / PREVIEW_FILES[0], products.dsm))
    if products.ortho is not None:
        written.append(write_cog(out / PREVIEW_FILES[1], products.ortho))
    return written
