"""Products of a run: georeferenced cloud, DSM + count, true ortho, camera status.

Frames (see :mod:`zedmap_gis.georef` and :class:`zedmap_gis.model.LocalFrame`):

* **model frame**: the fused reconstruction and the window poses / depth maps;
* **local project frame**: ``georef.apply(model)`` (metres, CRS minus the
  origin); :class:`~zedmap_gis.model.Products` holds the cloud and poses here;
* **CRS**: local + ``local_frame.origin``; raster grids and their transforms
  are in CRS metres, DSM values are CRS heights.

:func:`build_products` is what the runner calls once fusion is finished;
:func:`zedmap_gis.products.preview.write_previews` makes the lightweight
live previews during ``zedmap watch``.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..depth import load_depth
from ..errors import ZedmapError
from ..georef import Similarity
from ..model import (
    CloudChunks,
    Cluster,
    DepthMap,
    Frame,
    LocalFrame,
    PointCloud,
    Products,
    Raster,
    WindowResult,
    cloud_chunks,
)
from .cameras import footprints, frame_status, local_poses, window_cameras
from .dsm import DSM_NODATA, IsolatedPoints, MaxRaster, build_grid, choose_cell, dsm_rasters, fill_gaps, working_gsd
from .grid import Grid
from .ortho import LocalView, OrthoParams, true_ortho
from .visibility import SampleClaims, visibility_filter

__all__ = [
    "DSM_NODATA",
    "Grid",
    "LocalView",
    "OrthoParams",
    "build_products",
    "cloud_to_local",
    "frame_tags",
    "local_view",
    "visibility_filter",
]


# Fused points per visibility-filter tile: bounds the filter's working memory (about
# 150 bytes per point, times the tiles filtered at once) whatever the flight's area.
VISIBILITY_TILE_POINTS = 750_000


def _noop_log(event: str, **fields: Any) -> None:
    return None


def _warn(log: Any, message: str, **fields: Any) -> None:
    if hasattr(log, "warning"):
        log.warning(message, **fields)
    else:
        log("warning", level="warning", message=message, **fields)


def frame_tags(local_frame: LocalFrame) -> dict[str, str]:
    """GeoTIFF metadata tags saying which frame the product is in."""
    if local_frame.georeferenced and local_frame.crs:
        return {"ZEDMAP_FRAME": f"project CRS {local_frame.crs}", "ZEDMAP_GEOREFERENCED": "yes"}
    text = "local frame, not georeferenced"
    if not local_frame.metric:
        text += ", arbitrary scale"
    return {"ZEDMAP_FRAME": text, "ZEDMAP_GEOREFERENCED": "no",
            "ZEDMAP_METRIC": "yes" if local_frame.metric else "no"}


def cloud_to_local(cloud: PointCloud, georef: Similarity) -> PointCloud:
    """A model-frame cloud in the local project frame (points scaled/rotated/shifted, normals rotated)."""
    pts = georef.apply(cloud.points) if len(cloud.points) else np.zeros((0, 3))
    normals = None
    if cloud.normals is not None and len(cloud.normals):
        normals = (np.asarray(cloud.normals, dtype=np.float64) @ georef.R.T).astype(np.float32)
    return PointCloud(points=pts, colors=cloud.colors, normals=normals, info=dict(cloud.info))


def local_view(depth: DepthMap, georef: Similarity) -> LocalView:
    """A model-frame depth map as a :class:`LocalView` (pose mapped, depth x georef scale)."""
    pose = georef.apply_pose(depth.pose)
    return LocalView(
        frame=depth.frame, cluster=depth.cluster, R=pose.R, C=pose.C, camera=depth.camera,
        depth=np.asarray(depth.depth, dtype=np.float32) * np.float32(georef.s), image=depth.image,
    )


def _config_fill(config: Any) -> float:
    """``products.dsm_fill_m`` of a run config (0 = no gap filling, also without a config)."""
    return float(getattr(getattr(config, "products", None), "dsm_fill_m", 0.0) or 0.0)


def _config_cell(config: Any) -> float:
    """The requested DSM cell: ``products.dsm_cell`` (metres; 0 = auto)."""
    return float(getattr(getattr(config, "products", None), "dsm_cell", 0.0) or 0.0)


def _depth_summaries(
    records: list[dict[str, Any]], georef: Similarity, warn: Callable[[str], None]
) -> list[dict[str, Any]]:
    """Per depth map: path, frame, cluster, median depth and GSD (local metres)."""
    out = []
    for rec in records:
        path = Path(rec["path"])
        try:
            dm = load_depth(path)
        except (OSError, KeyError, ValueError) as exc:
            warn(f"cannot read depth map {path}: {exc}")
            continue
        d = dm.depth[np.isfinite(dm.depth) & (dm.depth > 0)]
        med = float(np.median(d)) * georef.s if d.size else float("nan")
        out.append({"path": str(path), "frame": dm.frame, "cluster": dm.cluster,
                    "valid": float(np.isfinite(dm.depth).mean()), "median_depth_m": med,
                    "gsd_m": med / dm.camera.fx if d.size else float("nan"),
                    "width": dm.camera.width, "height": dm.camera.height, "backend": dm.backend})
    return out


class _Views:
    """The depth-map views, iterable several times: kept in memory up to ``budget`` bytes, else re-read."""

    def __init__(self, summaries: list[dict[str, Any]], georef: Similarity, budget: int = 768 << 20) -> None:
        self.summaries = summaries
        self.georef = georef
        self.budget = budget
        self._cache: dict[str, LocalView] = {}
        self._bytes = 0
        self._lock = threading.Lock()  # several visibility tiles iterate at once

    def __iter__(self) -> Iterator[LocalView]:
        for s in self.summaries:
            with self._lock:
                view = self._cache.get(s["path"])
            if view is None:
                view = local_view(load_depth(Path(s["path"])), self.georef)
                size = view.depth.nbytes + (view.image.nbytes if view.image is not None else 0)
                with self._lock:
                    if s["path"] not in self._cache and self._bytes + size <= self.budget:
                        self._cache[s["path"]] = view
                        self._bytes += size
            yield view


def _add_stats(total: dict[str, Any] | None, part: dict[str, Any]) -> dict[str, Any]:
    """Visibility-filter statistics of one more chunk added to those of the chunks before."""
    if total is None:
        return {**part, "chunks": 1}
    out = dict(total)
    for k, v in part.items():
        if k == "views":
            out[k] = max(out[k], v)
        elif k in ("points_in", "points_supported", "free_space_violations", "fused_points_kept",
                   "points_out", "tiles"):
            out[k] = out[k] + v
    out["chunks"] += 1
    return out


def seen_coverage(
    dsm: Raster, windows: list[WindowResult], frames: dict[int, Frame], georef: Similarity,
    local_frame: LocalFrame, warn: Callable[[str], None] = lambda m: None,
) -> dict[str, Any]:
    """The fraction of the ground two or more frames see that ``dsm`` covers
    (:func:`zedmap_gis.metrics.coverage.seen_ground_coverage`), from the solved poses
    (GNSS-only poses of failed windows left out) and refined cameras, in the CRS."""
    from ..metrics.coverage import seen_ground_coverage
    from ..model import Pose

    poses = {i: Pose(p.R, local_frame.to_crs(p.C)) for i, p in local_poses(windows, georef, False).items()}
    try:
        return seen_ground_coverage(poses, window_cameras(frames, windows), dsm)
    except ZedmapError as exc:
        warn(f"coverage of the ground two or more frames see not computed: {exc}")
        return {"status": "error", "message": str(exc)}


def build_products(
    cloud: PointCloud | CloudChunks,
    georef: Similarity | None,
    georef_stats: dict[str, Any],
    depth_records: list[dict[str, Any]],
    frames: dict[int, Frame],
    windows: list[WindowResult],
    clusters: list[Cluster],
    local_frame: LocalFrame | None,
    config: Any,
    log: Callable[..., None] = _noop_log,
    ortho_params: OrthoParams | None = None,
    spill_dir: str | Path | None = None,
) -> Products:
    """Georeference the fused cloud and make the DSM, count raster, true ortho and camera status.

    ``cloud`` is the fuser's model-frame cloud, a :class:`PointCloud` or a
    :class:`CloudChunks` store, read one chunk at a time and not kept;
    ``spill_dir`` (optional) where the products' own chunks go when the cloud
    comes in several chunks (``filtered/`` while they are made, ``cloud/`` for
    the final local-frame cloud, :attr:`Products.cloud`; in memory without it,
    or for a one-chunk cloud); ``georef`` maps model to the
    local project frame (``None`` = identity); ``depth_records`` the runner's
    records (``path`` of each ``work/depth_XXXX.npz``). ``config`` is the
    run's :class:`~zedmap_gis.config.RunConfig` (``products.dsm_cell`` metres,
    0 = about twice the working GSD). Returns :class:`Products` with the
    cloud and poses in the local frame, rasters on a CRS grid, and
    ``report`` entries (``dsm``, ``ortho``, ``fusion``, ``georef``,
    ``frames``, ``depth_maps``, ``project_frame``, ``coverage``: the fraction of
    the ground two or more solved frames see that the DSM covers,
    :func:`seen_coverage`) for the report writer.
    """
    t0 = time.perf_counter()
    georef = georef if georef is not None else Similarity()
    if local_frame is None:
        local_frame = LocalFrame(crs=None, origin=np.zeros(3), georeferenced=False, metric=False)

    def warn(msg: str) -> None:
        _warn(log, msg)

    tags = frame_tags(local_frame)
    crs = local_frame.crs if local_frame.georeferenced else None
    products = Products(frame=local_frame, frames=[frames[i] for i in sorted(frames)],
                        clusters=list(clusters), windows=list(windows))
    report: dict[str, Any] = {
        "project_frame": {**local_frame.to_dict(), "tags": tags},
        "georef": {**(georef_stats or {}), "similarity": georef.to_dict()},
    }

    # Depth maps and the working GSD.
    s = georef.s
    fusion = dict(cloud.info)
    if fusion.get("voxel_size"):
        fusion["voxel_size_local_m"] = float(fusion["voxel_size"]) * s
    report["fusion"] = fusion
    summaries = _depth_summaries(depth_records, georef, warn)
    gsd = working_gsd(x["gsd_m"] for x in summaries)
    report["depth_maps"] = summaries
    views = _Views(summaries, georef)
    cell, cell_source = choose_cell(_config_cell(config), gsd, fusion.get("voxel_size_local_m"))

    # The fused cloud, one chunk at a time (a long flight's cloud never has to fit in
    # memory): to the local frame, through the visibility filter (asked for by the fuser,
    # tolerances in model metres), counted for the isolated-point test.
    vf = fusion.get("visibility_filter") if summaries else None
    claims = SampleClaims()
    if not isinstance(cloud, CloudChunks) or cloud.chunk_count <= 1:
        # One chunk is the fuser's live grid, already in memory and bounded by the grid's
        # capacity: its products stay in memory too (no disk round trip for short flights).
        spill_dir = None
    filtered = CloudChunks(Path(spill_dir) / "filtered" if spill_dir is not None else None)
    stray = IsolatedPoints(bin_m=max(5.0, 50.0 * cell))
    vstats: dict[str, Any] | None = None
    n_fused = 0
    for chunk in cloud_chunks(cloud):
        local = cloud_to_local(chunk, georef)
        del chunk
        n_fused += len(local.points)
        if vf:
            local, st = visibility_filter(local, views, float(vf["support_tol"]) * s, float(vf["free_tol"]) * s,
                                          refine=str(vf.get("refine", "samples")), tile_points=VISIBILITY_TILE_POINTS,
                                          workers=min(4, os.cpu_count() or 1), claims=claims)
            vstats = _add_stats(vstats, st)
        stray.add(local_frame.to_crs(local.points))
        filtered.append(local)
        del local
    del cloud  # the model-frame store is not needed any more (unless the caller holds it)
    fusion["points_fused"] = n_fused
    if vstats is not None:
        fusion["visibility_filter"] = vstats
    fusion["points"] = len(filtered)

    # Poses, status, footprints.
    poses = local_poses(windows, georef)
    products.poses = poses
    products.frame_status = frame_status(frames, windows, clusters)

    # DSM: stray points left out, the rest rasterised chunk by chunk (max height per cell).
    ground_z_local: float | None = None
    kept_xy = stray.kept_bounds()
    kept = CloudChunks(Path(spill_dir) / "cloud" if spill_dir is not None else None, info=fusion)
    products.cloud = kept
    if len(filtered) and kept_xy is not None:
        grid = build_grid(kept_xy, cell, warn)
        raster = MaxRaster(grid)
        dropped = 0
        for chunk, file in filtered.entries():
            pts_crs = local_frame.to_crs(chunk.points)
            keep = stray.keep(pts_crs)
            if not keep.all():
                file = None  # rewritten below: not the same points any more
                dropped += int((~keep).sum())
                pts_crs = pts_crs[keep]
                chunk = PointCloud(points=chunk.points[keep],
                                   colors=chunk.colors[keep] if chunk.colors is not None else None,
                                   normals=chunk.normals[keep] if chunk.normals is not None else None)
            raster.add(pts_crs)
            kept.append(chunk, file)
            del chunk, pts_crs
        filtered.discard()
        if dropped:
            warn(f"{dropped} isolated fused point(s) far from the mapped area left out of the products")
        fusion["points"] = len(kept)
        H, count = raster.result()
        del raster
        filled = fill_gaps(H, grid.cell, _config_fill(config))
        products.dsm, products.dsm_count = dsm_rasters(H, count, grid, crs, tags)
        valid = np.isfinite(H)
        H_local = H - float(local_frame.origin[2])
        if valid.any():
            ground_z_local = float(np.nanpercentile(H_local, 25))
        report["dsm"] = {
            **grid.to_dict(),
            "cell_source": cell_source,
            "gsd_m": gsd,
            "crs": crs,
            "nodata": DSM_NODATA,
            "valid_cells": int(valid.sum()),
            "valid_fraction_of_grid": float(valid.mean()),
            "z_min": float(np.nanmin(H)) if valid.any() else None,
            "z_max": float(np.nanmax(H)) if valid.any() else None,
            "points_used": len(kept),
            "points_dropped_isolated": dropped,
            "cloud_chunks": kept.chunk_count,
            "count_max": int(count.max()) if count.size else 0,
            "filled_cells": int(filled.sum()),
            "definition": "maximum fused elevation per cell (CRS height, m); gaps up to products.dsm_fill_m "
                          "interpolated (their dsm_count is 0); nodata elsewhere without a point",
        }
        report["coverage"] = seen_coverage(products.dsm, windows, frames, georef, local_frame, warn)
        # True ortho on the same grid.
        if summaries:
            rgba, ostats = true_ortho(H_local, grid, local_frame.origin, views, ortho_params)
            ortho_tags = {**tags, "ZEDMAP_PRODUCT": "true ortho (RGB + alpha; alpha 0 = unseen)",
                          "ZEDMAP_CELL_M": f"{grid.cell:g}"}
            products.ortho = Raster(data=rgba, transform=grid.transform, crs=crs, nodata=None,
                                    band_names=("red", "green", "blue", "alpha"), tags=ortho_tags)
            report["ortho"] = ostats
        else:
            warn("no depth maps: no true ortho")
            report["ortho"] = {"status": "no depth maps"}
    else:
        filtered.discard()
        warn("the fused cloud is empty: no DSM and no ortho")
        report["dsm"] = {"status": "empty cloud"}
        report["ortho"] = {"status": "empty cloud"}
        report["coverage"] = {"status": "empty cloud", "fraction": 0.0}

    fps, fp_src = footprints(frames, poses, clusters, ground_z_local)
    products.footprints = fps
    status_counts: dict[str, int] = {}
    for st in products.frame_status.values():
        status_counts[st] = status_counts.get(st, 0) + 1
    depth_frames = {x["frame"]: x["cluster"] for x in summaries}
    report["frames"] = {
        "counts": status_counts,
        "footprint_source": fp_src,
        "ground_z_local_m": ground_z_local,
        "status": {frames[i].name: {"index": i, "status": st, "depth_map": i in depth_frames,
                                    "cluster": depth_frames.get(i)}
                   for i, st in sorted(products.frame_status.items())},
    }
    report["products_seconds"] = round(time.perf_counter() - t0, 3)
    products.report = report
    log("products_built", points=len(kept),
        dsm_cells=report["dsm"].get("valid_cells"), cell_m=report["dsm"].get("cell_m"),
        ortho_coverage=report["ortho"].get("coverage_of_dsm"), seen_coverage=report["coverage"].get("fraction"),
        seconds=report["products_seconds"])
    return products
