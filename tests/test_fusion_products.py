"""Fusion (``tsdf``) and products (DSM, count, true ortho, cloud, cameras) against ground truth.

The simulated flight gives true poses, true depth maps, a true DSM (a column
height field) and a true ortho. Depth maps are built from the true depth of
a few frames, fused in a *model frame* that differs from the project frame
by a known similarity (so georeferencing is exercised), turned into
products and written by the ``cog``, ``laz`` and ``geojson`` writers.

Accuracy is measured on the product grid: the truth reduced to each DSM
cell is the maximum of the true surface over that cell (the DSM's own
definition: the maximum elevation in the cell). The GSD is the working GSD
of the depth maps (median depth / fx, metres per pixel at the 512-pixel
processing width).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import laspy
import numpy as np
import pytest
import rasterio
from affine import Affine
from rio_cogeo.cogeo import cog_validate
from scipy.spatial.transform import Rotation

from zedmap_gis.depth import load_depth, save_depth
from zedmap_gis.geometry import rotation_from_ypr
from zedmap_gis.georef import Similarity
from zedmap_gis.model import (
    BAStats,
    CameraModel,
    CloudChunks,
    Cluster,
    DepthMap,
    Frame,
    LocalFrame,
    PointCloud,
    Pose,
    WindowResult,
)
from zedmap_gis.plugins import load_registry
from zedmap_gis.products import OrthoParams, build_products, local_view
from zedmap_gis.products.dsm import DSM_NODATA, rasterize_max
from zedmap_gis.products.grid import Grid
from zedmap_gis.products.ortho import true_ortho
from zedmap_gis.products.preview import PREVIEW_FILES, PreviewMosaic, build_preview, write_previews
from zedmap_gis.products.visibility import visibility_filter
from zedmap_gis.stages import StageContext

try:
    from zedmap_gis.simulate import SimParams, simulate
except ImportError:  # pragma: no cover - the simulator ships with the package
    simulate = None

WRITERS = ("cog", "laz", "geojson")
#: The simulated flight: 12 frames in 2 strips at the processing width (512 px), default scene.
SIM_PARAMS = dict(frames=12, strips=2, width=512, height=384, seed=3)
#: Model frame = GEOREF^-1(project frame): scale, a rotation (mostly about z) and a shift.
GEOREF = Similarity(
    s=1.25,
    R=Rotation.from_euler("zyx", [17.0, 0.8, -0.5], degrees=True).as_matrix(),
    t=np.array([12.0, -7.5, 3.0]),
)


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------
def to_model(pose_local: Pose, depth_local: np.ndarray, georef: Similarity) -> tuple[Pose, np.ndarray]:
    """A local-frame pose and depth map expressed in the model frame of ``georef``."""
    R = np.asarray(pose_local.R) @ georef.R
    C = georef.inverse_apply(np.asarray(pose_local.C)[None])[0]
    return Pose(R=R, C=C), (depth_local / georef.s).astype(np.float32)


def fuse_and_save(fuser: Any, depth_maps: list[DepthMap], work: Path) -> list[dict[str, Any]]:
    """Integrate each depth map and save it under ``work`` as the runner does; the depth records."""
    records = []
    for dm in depth_maps:
        fuser.integrate(dm)
        path = work / f"depth_{dm.cluster:04d}.npz"
        save_depth(path, dm)
        records.append({"cluster": dm.cluster, "frame": dm.frame, "path": str(path)})
    return records


def make_products(
    out: Path,
    depth_maps: list[DepthMap],
    local_frame: LocalFrame,
    georef: Similarity | None,
    frames: dict[int, Frame] | None = None,
    windows: list[WindowResult] | None = None,
    clusters: list[Cluster] | None = None,
    fuser_params: dict[str, Any] | None = None,
) -> tuple[Any, list[Path], Any]:
    """Fuse model-frame depth maps with the registered ``tsdf`` fuser, build products, run the writers."""
    registry = load_registry()
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    ctx = StageContext(out_dir=out)
    impl = registry.get("fuser", "tsdf").impl
    fuser = registry.create("fuser", "tsdf", impl.params_type(**(fuser_params or {})), ctx)
    records = fuse_and_save(fuser, depth_maps, work)
    cloud = fuser.finalize()
    products = build_products(
        cloud=cloud, georef=georef, georef_stats={"status": "test"}, depth_records=records,
        frames=frames or {}, windows=windows or [], clusters=clusters or [], local_frame=local_frame,
        config=SimpleNamespace(products=SimpleNamespace(dsm_cell=0.0)),
    )
    paths: list[Path] = []
    for name in WRITERS:
        writer = registry.create("writer", name, registry.get("writer", name).impl.params_type(), ctx)
        paths += writer.write(products, out)
    return products, paths, fuser


def read_band(path: Path, band: int = 1) -> tuple[np.ndarray, Affine, Any, Any]:
    with rasterio.open(path) as ds:
        return ds.read(band), ds.transform, ds.nodata, ds.crs


def truth_max(
    T: np.ndarray, tt: Affine, g: Affine, shape: tuple[int, int], seen: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Maximum of a column height field ``T`` (transform ``tt``) over each cell of grid ``g``.

    Every truth column counts in each product cell it overlaps (a truth cell
    is smaller than a product cell, so it overlaps at most 2 x 2 of them).
    Returns ``(max, observed)``: ``observed`` is the fraction of the columns
    overlapping each cell that ``seen`` (a mask on the truth grid) marks as
    seen by a depth map (NaN without ``seen`` or for cells no column overlaps).
    """
    rows, cols = np.indices(T.shape)
    eps = 1e-6
    xl = tt.c + cols * tt.a
    yt = tt.f + rows * tt.e
    n = shape[0] * shape[1]
    out = np.full(n, -np.inf)
    total = np.zeros(n)
    obs = np.zeros(n)
    ok0 = np.isfinite(T)
    corners = []
    for xx in (xl, xl + tt.a - eps):
        for yy in (yt, yt + tt.e + eps):
            ci = np.floor((xx - g.c) / g.a).astype(np.int64)
            ri = np.floor((g.f - yy) / -g.e).astype(np.int64)
            inside = ok0 & (ri >= 0) & (ri < shape[0]) & (ci >= 0) & (ci < shape[1])
            corners.append(np.where(inside, ri * shape[1] + ci, -1))
    for k, flat in enumerate(corners):
        new = flat >= 0
        for prev in corners[:k]:
            new &= flat != prev  # count each (cell, column) pair once
        np.maximum.at(out, flat[new], T[new])
        np.add.at(total, flat[new], 1.0)
        if seen is not None:
            np.add.at(obs, flat[new], seen[new].astype(float))
    out = out.reshape(shape)
    out[~np.isfinite(out)] = np.nan
    frac = np.where(total > 0, obs / np.maximum(total, 1), np.nan) if seen is not None else np.full(n, np.nan)
    return out, frac.reshape(shape)


def seen_columns(T: np.ndarray, tt: Affine, views: list[Any], origin: np.ndarray, tol: float = 0.3) -> np.ndarray:
    """Mask of the truth columns whose top (cell centre) a view's depth map sees (nearest pixel, ``tol`` m)."""
    rows, cols = np.nonzero(np.isfinite(T))
    X = np.column_stack([tt.c + (cols + 0.5) * tt.a, tt.f + (rows + 0.5) * tt.e, T[rows, cols]]) - origin
    seen = np.zeros(len(X), bool)
    for view in views:
        Xc = (X - view.C) @ view.R.T
        ok = Xc[:, 2] > 0
        uv = np.full((len(X), 2), -1.0)
        uv[ok] = view.camera.project(Xc[ok])
        h, w = view.depth.shape
        ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        d = np.full(len(X), np.nan)
        d[ok] = view.depth[np.clip(np.rint(uv[ok, 1]).astype(int), 0, h - 1),
                           np.clip(np.rint(uv[ok, 0]).astype(int), 0, w - 1)]
        seen |= ok & (np.abs(d - Xc[:, 2]) < tol)
    out = np.zeros(T.shape, bool)
    out[rows[seen], cols[seen]] = True
    return out


def block_mean(img: np.ndarray, tt: Affine, g: Affine, shape: tuple[int, int]) -> np.ndarray:
    """Mean of a fine (bands, H, W) raster over each cell of grid ``g`` (by cell centres); NaN if none."""
    rows, cols = np.indices(img.shape[1:])
    x = tt.c + (cols + 0.5) * tt.a
    y = tt.f + (rows + 0.5) * tt.e
    ci = np.floor((x - g.c) / g.a).astype(int)
    ri = np.floor((g.f - y) / -g.e).astype(int)
    ok = (ri >= 0) & (ri < shape[0]) & (ci >= 0) & (ci < shape[1])
    flat = (ri * shape[1] + ci)[ok]
    n = np.bincount(flat, minlength=shape[0] * shape[1]).astype(float)
    out = np.full((img.shape[0], shape[0] * shape[1]), np.nan)
    for b in range(img.shape[0]):
        s = np.bincount(flat, weights=img[b][ok].astype(float), minlength=n.size)
        out[b] = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return out.reshape(img.shape[0], *shape)


# --------------------------------------------------------------------------
# A box-on-plane scene (no simulator needed): local frame, analytic ray casting
# --------------------------------------------------------------------------
BOXES = [(-20.13, -8.41, -15.27, 5.06, 12.0), (5.21, 17.13, 10.09, 22.37, 7.3), (8.33, 14.06, -30.18, -20.22, 20.0)]


def box_camera(width: int) -> CameraModel:
    w, h = 2000, 1500
    f = 24.0 / np.hypot(36.0, 24.0) * np.hypot(w, h)
    return CameraModel(w, h, f, f, (w - 1) / 2, (h - 1) / 2, -0.015, 0.004, source="synthetic").scaled_to_width(width)


def box_cast(camera: CameraModel, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """True z-depth (NaN = miss) and RGB of the box scene in ``camera``'s distorted grid."""
    h, w = camera.height, camera.width
    vv, uu = np.mgrid[0:h, 0:w]
    d = camera.pixel_rays(np.column_stack([uu.ravel(), vv.ravel()]).astype(float)) @ pose.R
    C = pose.C
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 2] < 0, -C[2] / d[:, 2], np.inf)
        kind = np.zeros(len(t), int)
        for k, (x0, x1, y0, y1, hz) in enumerate(BOXES, start=1):
            ta = (np.array([x0, y0, 0.0]) - C) / d
            tb = (np.array([x1, y1, hz]) - C) / d
            tn = np.nanmax(np.minimum(ta, tb), axis=1)
            tf = np.nanmin(np.maximum(ta, tb), axis=1)
            hit = (tn <= tf) & (tn > 0) & (tn < t)
            t[hit], kind[hit] = tn[hit], k
    X = C + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    col = np.zeros((len(t), 3), np.uint8)
    chk = ((np.floor(X[:, 0] / 2) + np.floor(X[:, 1] / 2)) % 2).astype(np.uint8)
    col[:] = np.column_stack([60 + 80 * chk, 130 + 50 * chk, np.full_like(chk, 50)])
    tops = np.array([0.0] + [b[4] for b in BOXES])
    roof = (kind > 0) & (np.abs(X[:, 2] - tops[kind]) < 1e-6)
    col[roof] = (220, 30, 30)
    col[(kind > 0) & ~roof] = (90, 90, 200)
    depth = np.where(np.isfinite(t), t, np.nan).astype(np.float32).reshape(h, w)
    return depth, col.reshape(h, w, 3)


def box_views(n: int, spacing: float, width: int, georef: Similarity, y0: float | None = None) -> list[DepthMap]:
    """``n`` nadir-ish views along y (local frame), as model-frame depth maps."""
    cam = box_camera(width)
    rng = np.random.default_rng(1)
    y0 = -spacing * (n - 1) / 2 if y0 is None else y0
    out = []
    for i in range(n):
        R = rotation_from_ypr(0.0, -90.0 + rng.normal(0, 2), rng.normal(0, 2))
        pose = Pose(R=R, C=np.array([rng.normal(0, 1), y0 + i * spacing, 60.0]))
        d, img = box_cast(cam, pose)
        pm, dm = to_model(pose, d, georef)
        out.append(DepthMap(frame=i, depth=dm, confidence=np.ones_like(dm), camera=cam, pose=pm,
                            image=img, cluster=i, backend="truth"))
    return out


# --------------------------------------------------------------------------
# The simulated flight
# --------------------------------------------------------------------------
@dataclass
class SimRun:
    flight: Any
    doc: dict[str, Any]
    out: Path
    products: Any
    paths: list[Path]
    fuser: Any
    local_frame: LocalFrame
    frames: dict[int, Frame]
    depth_maps: list[DepthMap]


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> SimRun:
    if simulate is None:
        pytest.skip("zedmap_gis.simulate is not available")
    base = tmp_path_factory.mktemp("fusion_sim")
    flight = simulate(base / "flight", SimParams(**SIM_PARAMS))
    doc = json.loads(flight.poses_json.read_text())
    cam = CameraModel.from_dict(doc["camera"])
    c0 = np.array(doc["frames"][0]["C"])
    local_frame = LocalFrame(crs=flight.crs, origin=np.array([round(c0[0], -2), round(c0[1], -2), round(c0[2])]))
    import cv2

    frames: dict[int, Frame] = {}
    model_poses: dict[int, Pose] = {}
    for f in doc["frames"]:
        i = f["index"]
        local_pose = Pose(np.array(f["R"]), np.array(f["C"]) - local_frame.origin)
        frames[i] = Frame(path=flight.images_dir / f["name"], name=f["name"], width=cam.width,
                          height=cam.height, camera=cam, index=i, position=local_pose.C.copy())
        model_poses[i] = to_model(local_pose, np.zeros((1, 1)), GEOREF)[0]
    # Clusters and windows as the runner would leave them: anchors carried over, one
    # member outside its window, a failed last window (GNSS-only poses).
    spec = [([0, 1], [0, 1], 1, []), ([2, 3], [2, 3], 3, [1]), ([4, 5, 6, 7], [5, 6, 7], 6, [3]),
            ([8, 9], [8, 9], 9, [7]), ([10, 11], [10, 11], 11, [])]
    clusters, windows = [], []
    for k, (members, window, middle, fixed) in enumerate(spec):
        clusters.append(Cluster(id=k, frames=members, window=window, middle=middle))
        windows.append(WindowResult(
            cluster=k, poses={i: model_poses[i] for i in window + fixed},
            stats=BAStats(backend="test", converged=k != 4), points=np.zeros((0, 3)),
            fixed=fixed, fallback=k == 4))
    depth_maps = []
    for k, (_, _, middle, _) in enumerate(spec):
        f = doc["frames"][middle]
        depth = np.load(flight.truth_dir / f["depth"])
        img = cv2.cvtColor(cv2.imread(str(flight.images_dir / f["name"])), cv2.COLOR_BGR2RGB)
        local_pose = Pose(np.array(f["R"]), np.array(f["C"]) - local_frame.origin)
        pm, dm = to_model(local_pose, depth, GEOREF)
        depth_maps.append(DepthMap(frame=middle, depth=dm, confidence=np.ones_like(dm), camera=cam,
                                   pose=pm, image=img, cluster=k, backend="truth"))
    out = base / "out"
    products, paths, fuser = make_products(out, depth_maps, local_frame, GEOREF, frames, windows, clusters)
    return SimRun(flight, doc, out, products, paths, fuser, local_frame, frames, depth_maps)


def _seen_cells(run: SimRun, shape: tuple[int, int], g: Affine, T: np.ndarray, tt: Affine) -> np.ndarray:
    """Product cells whose true surface point (cell centre, true height there) a depth map sees."""
    rows, cols = np.indices(shape)
    x = g.c + (cols.ravel() + 0.5) * g.a
    y = g.f + (rows.ravel() + 0.5) * g.e
    tc = np.clip(np.floor((x - tt.c) / tt.a).astype(int), 0, T.shape[1] - 1)
    tr = np.clip(np.floor((y - tt.f) / tt.e).astype(int), 0, T.shape[0] - 1)
    z = T[tr, tc]
    X = np.column_stack([x, y, z]) - run.local_frame.origin
    seen = np.zeros(len(X), bool)
    for dm in run.depth_maps:
        view = local_view(dm, GEOREF)
        Xc = (X - view.C) @ view.R.T
        ok = np.isfinite(z) & (Xc[:, 2] > 0)
        uv = np.full((len(X), 2), -1.0)
        uv[ok] = view.camera.project(Xc[ok])
        h, w = view.depth.shape
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        d = np.full(len(X), np.nan)
        d[ok] = view.depth[np.rint(uv[ok, 1]).astype(int), np.rint(uv[ok, 0]).astype(int)]
        seen |= ok & (np.abs(d - Xc[:, 2]) < 0.3)
    return seen.reshape(shape)


# --------------------------------------------------------------------------
# Simulator: accuracy
# --------------------------------------------------------------------------
def test_sim_dsm_accuracy_and_completeness(sim: SimRun) -> None:
    """RMSE <= 2 GSD over the cells the depth maps observe entirely; completeness >= 90%.

    A cell only partly observed (cut by a roof's shadow or the edge of the
    mapped area) holds the maximum of what was seen, while the truth holds
    the maximum of the whole cell; those cells (a few per cent) are
    reported in a strict RMSE over every common cell, with a looser bound.
    """
    z_dsm, g, nodata, _ = read_band(sim.out / "dsm.tif")
    z_dsm = np.where(z_dsm == nodata, np.nan, z_dsm.astype(float))
    z_true, tt, tnodata, _ = read_band(sim.flight.dsm)
    z_true = np.where(z_true == tnodata, np.nan, z_true.astype(float))
    views = [local_view(dm, GEOREF) for dm in sim.depth_maps]
    seen = seen_columns(z_true, tt, views, sim.local_frame.origin)
    z_true_max, observed = truth_max(z_true, tt, g, z_dsm.shape, seen)
    gsd = sim.products.report["dsm"]["gsd_m"]
    assert abs(gsd - sim.flight.gsd) / sim.flight.gsd < 0.1  # working GSD ~ the simulator's nominal one
    assert sim.products.report["dsm"]["cell_m"] == pytest.approx(2 * gsd, rel=0.05)
    both = np.isfinite(z_dsm) & np.isfinite(z_true_max)
    full = both & (observed == 1.0)
    err = z_dsm[full] - z_true_max[full]
    rmse = float(np.sqrt(np.mean(err**2)))
    err_all = z_dsm[both] - z_true_max[both]
    rmse_all = float(np.sqrt(np.mean(err_all**2)))
    print(f"DSM RMSE {rmse:.3f} m = {rmse / gsd:.2f} GSD over {full.sum()} fully observed cells "
          f"({full.sum() / both.sum():.1%} of common cells), median {np.median(err):+.4f} m; "
          f"strict over all {both.sum()} common cells {rmse_all:.3f} m = {rmse_all / gsd:.2f} GSD")
    assert full.sum() >= 0.9 * both.sum()
    assert rmse <= 2.0 * gsd
    assert rmse_all <= 3.0 * gsd
    assert abs(np.median(err)) < 0.05
    seen_cells = _seen_cells(sim, z_dsm.shape, g, z_true, tt)
    completeness = float(np.isfinite(z_dsm)[seen_cells].mean())
    print(f"completeness {completeness:.3f} of {seen_cells.sum()} cells the depth maps see")
    assert completeness >= 0.90
    # The DSM is in CRS heights (the truth's elevation range), not local ones.
    assert np.nanmin(z_dsm) > np.nanmin(z_true) - 1.0 and np.nanmax(z_dsm) < np.nanmax(z_true) + 1.0


def test_sim_dsm_count_and_no_invented_values(sim: SimRun) -> None:
    """DSM = max of the fused cloud per cell, count = points per cell, nodata exactly where count is 0."""
    z_dsm, g, nodata, _ = read_band(sim.out / "dsm.tif")
    cnt, g2, _, _ = read_band(sim.out / "dsm_count.tif")
    assert g == g2 and cnt.dtype == np.uint16
    pts = sim.local_frame.to_crs(sim.products.cloud.load().points)
    grid = Grid(x0=g.c, y1=g.f, cell=g.a, rows=z_dsm.shape[0], cols=z_dsm.shape[1])
    z_cloud, count = rasterize_max(pts, grid)
    valid = z_dsm != nodata
    assert np.array_equal(valid, cnt > 0)
    assert np.array_equal(count, cnt.astype(np.int64))
    assert np.array_equal(z_dsm[valid], z_cloud[valid].astype(np.float32))
    assert not np.isfinite(z_cloud[~valid]).any()
    # The written cloud is that cloud, to the millimetre.
    las = laspy.read(str(sim.out / "points.laz"))
    assert np.abs(np.column_stack([las.x, las.y, las.z]) - pts).max() <= 0.0005 + 1e-9


def _roof_polygon(b: dict[str, Any]) -> Any:
    from shapely.affinity import rotate, translate
    from shapely.geometry import box

    sx, sy = b["size"]
    return translate(rotate(box(-sx / 2, -sy / 2, sx / 2, sy / 2), b["angle_deg"], origin=(0, 0)), *b["center"])


def _outside_roof_colour(ortho: np.ndarray, alpha: np.ndarray, truth_rgb: np.ndarray, truth_z: np.ndarray,
                         g: Affine, b: dict[str, Any], others: list[Any], reach: float = 8.0) -> np.ndarray | None:
    """Distances (cells) from the true roof outline of the cells outside it that show the roof's colour.

    Near building ``b`` (within ``reach`` metres, on open ground: other buildings and whatever the
    true DSM ``truth_z`` shows more than 1 m above the building's foot, such as trees, are left
    out), an ortho cell shows the
    roof when its colour is clearly closer to the roof's true colour (median of the true ortho on
    the roof) than to the true ortho's colour at that cell. A leaning roof spills over one side by
    its relief displacement, in patches that touch the outline (only those count); a true ortho
    only blurs the outline itself. ``None`` when the roof
    does not stand out from its surroundings, or the building is too near the map's edge.
    """
    import shapely

    poly = _roof_polygon(b)
    (x0, y0, x1, y1) = poly.buffer(reach).bounds
    c0, c1 = int((x0 - g.c) / g.a), int(np.ceil((x1 - g.c) / g.a))
    r0, r1 = int((g.f - y1) / -g.e), int(np.ceil((g.f - y0) / -g.e))
    if r0 < 0 or c0 < 0 or r1 > alpha.shape[0] or c1 > alpha.shape[1]:
        return None
    rows, cols = np.mgrid[r0:r1, c0:c1]
    x = g.c + (cols + 0.5) * g.a
    y = g.f + (rows + 0.5) * g.e
    core = shapely.contains_xy(poly.buffer(-1.0), x, y)
    region = shapely.contains_xy(poly.buffer(reach), x, y) & ~shapely.contains_xy(poly, x, y)
    for other in others:
        region &= ~shapely.contains_xy(other.buffer(0.5), x, y)
    region &= truth_z[r0:r1, c0:c1] <= b["base_z"] + 1.0
    near = region & ~shapely.contains_xy(poly.buffer(1.5), x, y)
    t = truth_rgb[:, r0:r1, c0:c1]
    o = ortho[:, r0:r1, c0:c1].astype(float)
    seen = alpha[r0:r1, c0:c1] > 0
    if core.sum() < 30 or not np.isfinite(t[:, core | region]).all() or seen[core].mean() < 0.5:
        return None
    roof = np.median(t[:, core], axis=1)
    ring = region & shapely.contains_xy(poly.buffer(1.5), x, y)
    if min(np.linalg.norm(roof - np.median(t[:, m], axis=1)) for m in (ring, near)) < 40:
        return None
    to_roof = np.linalg.norm(o - roof[:, None, None], axis=0)
    to_truth = np.linalg.norm(o - t, axis=0)
    spill = region & seen & (to_roof + 15.0 < to_truth)
    dist = np.full(spill.shape, np.inf)
    dist[spill] = shapely.distance(poly.boundary, shapely.points(x[spill], y[spill])) / g.a
    # Only roof colour attached to the roof: patches reaching within 3 cells of the outline.
    from scipy import ndimage

    blobs, _ = ndimage.label(spill, structure=np.ones((3, 3), bool))
    touching = np.unique(blobs[spill & (dist <= 3.0)])
    attached = np.isin(blobs, touching[touching > 0])
    return dist[attached]


def _lean(d: np.ndarray) -> float:
    """Spill of roof colour beyond the outline (cells): the 90th percentile distance, 0 if (almost) none."""
    return float(np.percentile(d, 90)) if len(d) >= 10 else 0.0


def test_sim_true_ortho_no_lean(sim: SimRun) -> None:
    """Roof colours stay within 2 cells of the true roof outlines; a plain ortho would lean."""
    with rasterio.open(sim.out / "ortho.tif") as ds:
        rgba = ds.read()
        g = ds.transform
    with rasterio.open(sim.flight.ortho) as ds:
        truth = block_mean(ds.read()[:3], ds.transform, g, rgba.shape[1:])
    z_true, tt, tnodata, _ = read_band(sim.flight.dsm)
    truth_z = truth_max(np.where(z_true == tnodata, np.nan, z_true.astype(float)), tt, g, rgba.shape[1:])[0]
    everything = [b for b in sim.doc["scene"]["buildings"] if b["kind"] in ("building", "annex")]
    buildings = [b for b in everything if b["kind"] == "building" and b["height"] >= 5.0 and min(b["size"]) >= 6.0]
    measured = []
    for b in buildings:
        others = [_roof_polygon(o) for o in everything if o is not b]
        d = _outside_roof_colour(rgba[:3], rgba[3], truth, truth_z, g, b, others)
        if d is not None:
            measured.append((b, others, d))
    print("roof colour spill beyond the outline (cells), height:",
          [(round(_lean(d), 2), len(d), round(b["height"], 1)) for b, _, d in measured])
    assert len(measured) >= 3
    assert all(_lean(d) <= 2.0 for _, _, d in measured)

    # Control: one view draped on a flat ground plane (a plain ortho) shows each building off
    # that view's nadir displaced by its relief displacement h * r / H, and the measure sees it.
    z_dsm, _, nodata, _ = read_band(sim.out / "dsm.tif")
    valid = z_dsm != nodata
    origin = sim.local_frame.origin
    flat = np.where(valid, float(np.percentile(z_dsm[valid], 10)) - origin[2], np.nan)
    grid = Grid(x0=g.c, y1=g.f, cell=g.a, rows=z_dsm.shape[0], cols=z_dsm.shape[1])
    views = [local_view(dm, GEOREF) for dm in sim.depth_maps]
    checked = []
    for b, others, _ in measured:
        centre = np.array([*b["center"], b["base_z"] + b["height"]]) - origin
        best = None
        for view in views:
            u, v = view.camera.project(((centre - view.C) @ view.R.T)[None])[0]
            if 40 <= u <= view.camera.width - 40 and 40 <= v <= view.camera.height - 40:
                r = float(np.hypot(*(centre[:2] - view.C[:2])))
                if best is None or r > best[0]:
                    best = (r, view)
        if best is None:
            continue
        r, view = best
        lean = b["height"] * r / (view.C[2] - (b["base_z"] - origin[2])) / g.a  # cells, away from the nadir
        if lean < 6.0:
            continue
        leaning, _ = true_ortho(flat, grid, origin, [view], OrthoParams(tol_cells=1e6))
        d = _outside_roof_colour(leaning[:3], leaning[3], truth, truth_z, g, b, others,
                                 reach=max(8.0, 1.5 * lean * g.a))
        if d is not None:
            checked.append((round(_lean(d), 1), round(lean, 1)))
    print("plain-ortho control: roof colour spill (cells), expected lean (cells):", checked)
    # The spill can land on what the measure leaves out (trees, other buildings, outside the view),
    # so not every leaning building shows it; most do.
    leaning_seen = sum(spill > 2.0 for spill, _ in checked)
    assert checked and leaning_seen >= max(1, (len(checked) + 1) // 2)


def test_sim_ortho_unseen_transparent(sim: SimRun) -> None:
    with rasterio.open(sim.out / "ortho.tif") as ds:
        rgba = ds.read()
        assert ds.colorinterp[3] == rasterio.enums.ColorInterp.alpha
    z_dsm, _, nodata, _ = read_band(sim.out / "dsm.tif")
    alpha = rgba[3]
    assert set(np.unique(alpha)) <= {0, 255}
    assert not (alpha[z_dsm == nodata] > 0).any()  # nothing drawn where the DSM has no observation
    assert not rgba[:3, alpha == 0].any()
    assert (alpha > 0).sum() >= 0.95 * (z_dsm != nodata).sum()
    assert sim.products.report["ortho"]["coverage_of_dsm"] >= 0.95


# --------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------
def test_products_files_valid(sim: SimRun) -> None:
    out = sim.out
    names = {p.name for p in sim.paths}
    assert {"dsm.tif", "dsm_count.tif", "ortho.tif", "points.laz", "cameras.geojson", "clusters.geojson"} <= names
    for name in ("dsm.tif", "dsm_count.tif", "ortho.tif"):
        valid, errors, _warnings = cog_validate(str(out / name))
        assert valid, (name, errors)
    with rasterio.open(out / "dsm.tif") as ds:
        assert ds.dtypes == ("float32",) and ds.nodata == DSM_NODATA
        assert ds.crs.to_epsg() == 32633
        assert ds.profile["compress"].lower() == "deflate" and ds.profile["tiled"]
        assert ds.tags()["ZEDMAP_GEOREFERENCED"] == "yes"
        assert ds.overviews(1) or max(ds.shape) <= 512
        assert ds.transform.a == -ds.transform.e == sim.products.report["dsm"]["cell_m"]
        # Grid aligned to multiples of the cell in the CRS.
        assert abs(ds.transform.c / ds.transform.a - round(ds.transform.c / ds.transform.a)) < 1e-6
        with rasterio.open(out / "ortho.tif") as ortho:
            assert ortho.count == 4 and ortho.dtypes == ("uint8",) * 4
            assert ortho.transform == ds.transform and ortho.shape == ds.shape and ortho.crs == ds.crs
    rio = Path(sys.executable).with_name("rio")
    for name in ("dsm.tif", "ortho.tif"):
        info = json.loads(subprocess.run([str(rio), "info", str(out / name)], check=True,
                                         capture_output=True, text=True).stdout)
        assert info["crs"] == "EPSG:32633" and info["count"] in (1, 4)
    gdalinfo = shutil.which("gdalinfo")
    if gdalinfo is None:
        pytest.skip("gdalinfo (Debian's gdal-bin) is not installed: checked with rasterio's GDAL and rio only")
    for name in ("dsm.tif", "dsm_count.tif", "ortho.tif"):
        res = subprocess.run([gdalinfo, "-json", str(out / name)], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        info = json.loads(res.stdout)
        assert "32633" in json.dumps(info["coordinateSystem"])
        assert info["metadata"]["IMAGE_STRUCTURE"]["LAYOUT"] == "COG"


def test_laz_reads_back_with_crs(sim: SimRun) -> None:
    las = laspy.read(str(sim.out / "points.laz"))
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert las.header.parse_crs().to_epsg() == 32633
    assert np.allclose(las.header.scales, 0.001)
    pts = np.column_stack([las.x, las.y, las.z])
    assert len(pts) == len(sim.products.cloud.load().points) > 10000
    off = np.asarray(las.header.offsets)
    assert np.all(off <= pts.min(axis=0)) and np.all(pts.min(axis=0) - off < 1.0)
    assert np.allclose(off, np.round(off))
    # CRS coordinates: the truth DSM's footprint and elevations.
    with rasterio.open(sim.flight.dsm) as ds:
        b = ds.bounds
    assert b.left - 5 < pts[:, 0].min() and pts[:, 0].max() < b.right + 5
    assert b.bottom - 5 < pts[:, 1].min() and pts[:, 1].max() < b.top + 5
    assert 300 < np.median(pts[:, 2]) < 400
    rgb = np.column_stack([las.red, las.green, las.blue])
    assert rgb.max() > 255 and rgb.std() > 0  # 16-bit colours from the images


def test_cameras_geojson_status_and_report(sim: SimRun) -> None:
    gj = json.loads((sim.out / "cameras.geojson").read_text())
    centres = {f["properties"]["index"]: f["properties"] for f in gj["features"] if f["properties"]["kind"] == "centre"}
    foot = {f["properties"]["index"] for f in gj["features"] if f["properties"]["kind"] == "footprint"}
    status = {i: p["status"] for i, p in centres.items()}
    assert status == {0: "window", 1: "anchor", 2: "window", 3: "anchor", 4: "member", 5: "window",
                      6: "window", 7: "anchor", 8: "window", 9: "window", 10: "fallback", 11: "fallback"}
    assert foot == set(range(12)) - {4}  # the member has no pose and no cluster footprint here
    assert {i for i, p in centres.items() if p["depth_map"]} == {1, 3, 6, 9, 11}
    # Camera centres are georeferenced: the true positions (WGS84 in the geometry, CRS in x/y/z).
    for i, p in centres.items():
        if status[i] != "member":
            assert np.allclose([p["x"], p["y"], p["z"]], sim.doc["frames"][i]["C"], atol=1e-6)
    rep = sim.products.report
    assert rep["dsm"]["crs"] == "EPSG:32633" and rep["dsm"]["valid_cells"] > 0
    assert rep["fusion"]["maps_integrated"] == 5 and rep["fusion"]["backend"] == "tsdf"
    assert rep["frames"]["counts"]["anchor"] == 3
    json.dumps(rep, default=float)  # JSON-ready for the report writer


# --------------------------------------------------------------------------
# Box scene: local frame, memory bound, undistortion
# --------------------------------------------------------------------------
def test_local_frame_products_say_so(tmp_path: Path) -> None:
    georef = Similarity()
    views = box_views(3, 15.0, 256, georef)
    lf = LocalFrame(crs=None, origin=np.zeros(3), georeferenced=False, metric=False)
    products, _, _ = make_products(tmp_path, views, lf, None)
    with rasterio.open(tmp_path / "dsm.tif") as ds:
        assert ds.crs is None
        assert ds.tags()["ZEDMAP_FRAME"] == "local frame, not georeferenced, arbitrary scale"
    with rasterio.open(tmp_path / "ortho.tif") as ds:
        assert ds.tags()["ZEDMAP_GEOREFERENCED"] == "no"
    assert cog_validate(str(tmp_path / "dsm.tif"))[0]
    las = laspy.read(str(tmp_path / "points.laz"))
    assert las.header.parse_crs() is None
    notes = [v for v in las.header.vlrs if v.user_id == "zedmap_gis"]
    assert notes and b"not georeferenced" in notes[0].record_data
    gj = json.loads((tmp_path / "cameras.geojson").read_text())
    assert gj["zedmap"]["georeferenced"] is False and gj["zedmap"]["project_crs"] is None
    # Box roofs at their true heights (local frame, no origin).
    z_dsm = products.dsm.data[0]
    assert abs(z_dsm[z_dsm != DSM_NODATA].max() - 20.0) < 0.1


def assert_same_surfaces(cloud_free: PointCloud, cloud_bound: PointCloud) -> None:
    """The DSMs of both clouds cover the same cells at the same heights. Blocks created after a
    release start empty (Open3D reuses erased slots uncleared): no stale surfaces from elsewhere,
    so no raised cells."""
    grid = Grid.around(cloud_free.points, 0.5)
    Hf, _ = rasterize_max(cloud_free.points, grid)
    Hb, _ = rasterize_max(cloud_bound.points, grid)
    assert np.isfinite(Hb).sum() >= 0.98 * np.isfinite(Hf).sum()
    both = np.isfinite(Hf) & np.isfinite(Hb)
    assert np.median(np.abs(Hf[both] - Hb[both])) < 0.01
    assert np.percentile(np.abs(Hf[both] - Hb[both]), 99) < 0.05


def test_memory_bounded_fusion() -> None:
    """Released blocks keep the live hash map bounded while the cloud keeps every surface."""
    views = box_views(24, 12.0, 192, Similarity(), y0=-140.0)
    registry = load_registry()
    impl = registry.get("fuser", "tsdf").impl

    def fuse(**kw: Any) -> tuple[Any, PointCloud, list[int]]:
        fuser = registry.create("fuser", "tsdf", impl.params_type(**kw), None)
        sizes = []
        for v in views:
            fuser.integrate(v)
            sizes.append(fuser.active_blocks)
        return fuser, fuser.finalize().load(), sizes

    _, cloud_free, sizes_free = fuse(release_distance=-1.0, release_after=0)
    _, cloud_bound, sizes_bound = fuse(release_distance=60.0, release_after=0, release_batch=32)
    st = cloud_bound.info
    assert st["releases"] > 0 and st["released_points"] > 0
    assert max(sizes_bound) < 0.45 * max(sizes_free)  # bounded: the unbounded grid keeps growing
    assert max(sizes_bound[len(views) // 2:]) <= 1.3 * max(sizes_bound[: len(views) // 2])
    assert len(cloud_bound) >= 0.97 * len(cloud_free)
    assert_same_surfaces(cloud_free, cloud_bound)
    assert len(cloud_bound) <= 1.03 * len(cloud_free)


def test_long_flight_cloud_streams_through_disk(tmp_path: Path) -> None:
    """Released points go to disk (``work/fusion``) and the products read the cloud one chunk at
    a time: the same DSM and the same points as the cloud processed in one piece in memory, every
    depth sample once (also where chunks overlap), and a LAZ holding all of it."""
    views = box_views(24, 12.0, 192, Similarity(), y0=-140.0)
    lf = LocalFrame(crs="EPSG:32633", origin=np.array([533000.0, 5213000.0, 350.0]))
    registry = load_registry()
    impl = registry.get("fuser", "tsdf").impl
    out = tmp_path / "run"
    work = out / "work"
    work.mkdir(parents=True)
    fuser = registry.create("fuser", "tsdf", impl.params_type(release_distance=60.0, release_after=0,
                                                              release_batch=32), StageContext(out_dir=out))
    records = fuse_and_save(fuser, views, work)
    cloud = fuser.finalize()
    spilled = sorted((work / "fusion").glob("chunk_*.npz"))
    assert cloud.info["releases"] >= 2 and len(spilled) == cloud.chunk_count - 1 >= 2
    assert sum(len(np.load(p)["points"]) for p in spilled) == cloud.info["released_points"]
    config = SimpleNamespace(products=SimpleNamespace(dsm_cell=0.0))

    def products_of(c: Any, spill: Path | None) -> Any:
        return build_products(cloud=c, georef=None, georef_stats={"status": "test"}, depth_records=records,
                              frames={}, windows=[], clusters=[], local_frame=lf, config=config, spill_dir=spill)

    whole = products_of(cloud.load(), None)
    chunked = products_of(cloud, work)
    assert not (work / "filtered").exists()
    assert chunked.cloud.chunk_count == cloud.chunk_count and len(list((work / "cloud").glob("chunk_*.npz"))) >= 2
    assert chunked.report["fusion"]["visibility_filter"]["chunks"] == cloud.chunk_count
    assert np.array_equal(whole.dsm.data, chunked.dsm.data) and np.array_equal(whole.dsm_count.data,
                                                                               chunked.dsm_count.data)
    a = whole.cloud.load().points
    b = chunked.cloud.load().points
    assert len(a) == len(b) == len(np.unique(b, axis=0)) > 10_000
    np.testing.assert_array_equal(a[np.lexsort(a.T)], b[np.lexsort(b.T)])
    laz = registry.create("writer", "laz", registry.get("writer", "laz").impl.params_type(), None)
    (path,) = laz.write(chunked, out)
    las = laspy.read(str(path))
    raw = np.column_stack([las.X, las.Y, las.Z]).astype(np.int64)  # millimetres above the offsets
    want = np.round((b + lf.origin - np.asarray(las.header.offsets)) / 0.001).astype(np.int64)
    assert len(raw) == len(want)
    np.testing.assert_array_equal(raw[np.lexsort(raw.T)], want[np.lexsort(want.T)])


def test_stale_blocks_released_on_a_two_strip_flight() -> None:
    """Blocks no recent map touched are released (``release_after``): the live grid stays a few
    footprints large however far the flight goes, also when a second strip returns beside the first,
    and the products cover the same surfaces at the same heights."""
    out_leg = box_views(16, 12.0, 192, Similarity(), y0=-90.0)
    back_leg = box_views(16, 12.0, 192, Similarity(), y0=-90.0)[::-1]
    shift = np.array([25.0, 0.0, 0.0])  # second strip 25 m east: side overlap with the first
    back = [DepthMap(frame=16 + i, depth=v.depth, confidence=v.confidence, camera=v.camera,
                     pose=Pose(R=v.pose.R, C=v.pose.C + shift), image=v.image, cluster=16 + i, backend="truth")
            for i, v in enumerate(back_leg)]
    views = out_leg + back
    registry = load_registry()
    impl = registry.get("fuser", "tsdf").impl

    def fuse(**kw: Any) -> tuple[PointCloud, list[int]]:
        fuser = registry.create("fuser", "tsdf", impl.params_type(release_distance=-1.0, **kw), None)
        sizes = []
        for v in views:
            fuser.integrate(v)
            sizes.append(fuser.active_blocks)
        return fuser.finalize().load(), sizes

    cloud_free, sizes_free = fuse(release_after=0)
    cloud_bound, sizes_bound = fuse(release_after=3, release_batch=16, block_count=1)
    assert cloud_bound.info["releases"] > 0 and cloud_free.info["releases"] == 0
    # Allocated once from the first map (capacity_maps of them): the bounded grid never grows.
    assert cloud_bound.info["capacity_blocks"] >= max(sizes_bound) >= sizes_bound[0]
    assert cloud_bound.info["capacity_blocks"] <= 6 * sizes_bound[0] + 64
    assert max(sizes_bound) < 0.5 * max(sizes_free)
    # Flat: the second strip's live grid is no larger than the first strip's.
    assert max(sizes_bound[16:]) <= 1.25 * max(sizes_bound[:16])
    assert_same_surfaces(cloud_free, cloud_bound)
    # (The side overlap is fused again beside the released points: more points, same surfaces.)


@pytest.mark.parametrize("block_resolution", [2, 8])
def test_bounded_extraction_keeps_every_surface_point(block_resolution: int) -> None:
    """The fuser extracts with a point estimate (bounded buffers) and doubles it while Open3D's
    output comes back full (Open3D truncates silently at the estimate): nothing is lost."""
    registry = load_registry()
    impl = registry.get("fuser", "tsdf").impl
    fuser = registry.create("fuser", "tsdf", impl.params_type(block_resolution=block_resolution), None)
    for dm in box_views(3, 15.0, 160, Similarity()):
        fuser.integrate(dm)
    full = fuser._vbg.extract_point_cloud(float(fuser.params.weight_threshold))
    n = full.point.positions.shape[0]
    assert n > 10_000
    assert len(fuser._extract()[0]) == n
    assert len(fuser._extract(per_block=1)[0]) == n  # a first guess far too low: doubled until it fits


@pytest.mark.parametrize("refine", ["samples", "sample", "none"])
def test_visibility_filter_in_tiles_equals_one_pass(refine: str) -> None:
    """Cut into tiles (bounded memory), the visibility filter keeps exactly the points one pass keeps."""
    depth_maps = box_views(6, 12.0, 160, Similarity())
    registry = load_registry()
    fuser = registry.create("fuser", "tsdf", registry.get("fuser", "tsdf").impl.params_type(), None)
    for dm in depth_maps:
        fuser.integrate(dm)
    cloud = fuser.finalize().load()
    views = [local_view(dm, Similarity()) for dm in depth_maps]
    tol = 0.35 * cloud.info["sdf_trunc"]
    one, st1 = visibility_filter(cloud, views, tol, 2 * tol, refine=refine)
    tiled, st2 = visibility_filter(cloud, views, tol, 2 * tol, refine=refine, tile_points=len(cloud) // 5 + 1)
    assert st1["tiles"] == 1 and st2["tiles"] == 5
    assert 0 < st1["fused_points_kept"] < len(cloud) and st1["fused_points_kept"] == st2["fused_points_kept"]
    assert len(tiled) == len(one) > 0
    a = one.points[np.lexsort(one.points.T)]
    b = tiled.points[np.lexsort(tiled.points.T)]
    np.testing.assert_allclose(a, b)


def test_distorted_depth_integrates_at_true_positions() -> None:
    """Depth maps in a distorted grid land on the true surface (ground at z = 0, roofs at their heights)."""
    views = box_views(1, 1.0, 256, Similarity())
    registry = load_registry()
    fuser = registry.create("fuser", "tsdf", registry.get("fuser", "tsdf").impl.params_type(), None)
    fuser.integrate(views[0])
    cloud = fuser.finalize().load()
    pts = cloud.points
    assert len(pts) > 1000 and cloud.colors is not None and cloud.colors.dtype == np.uint8
    ground = pts[pts[:, 2] < 1.0]
    assert abs(np.median(ground[:, 2])) < 0.05
    # Ground reaches the image corners (the undistorted grid keeps the whole frame).
    r = np.hypot(ground[:, 0] - views[0].pose.C[0], ground[:, 1] - views[0].pose.C[1])
    cam = views[0].camera
    corner = cam.pixel_rays(np.array([[0.0, 0.0]]))[0]
    assert r.max() > 0.95 * 60.0 * np.hypot(corner[0], corner[1])


# --------------------------------------------------------------------------
# Live previews
# --------------------------------------------------------------------------
def test_preview_of_a_chunked_cloud_equals_the_whole(tmp_path: Path) -> None:
    """The live preview reads the fuser's store chunk by chunk (some on disk): the same DSM and
    highest-point colours as the cloud in one piece (ties to the later point, as in one piece)."""
    views = box_views(4, 15.0, 192, Similarity())
    registry = load_registry()
    fuser = registry.create("fuser", "tsdf", registry.get("fuser", "tsdf").impl.params_type(), None)
    for v in views:
        fuser.integrate(v)
    whole = fuser.snapshot().load()
    part = np.arange(len(whole.points)) * 3 // len(whole.points)  # three runs of the cloud's order
    store = CloudChunks(tmp_path / "chunks", info=whole.info)
    for k in range(3):
        sel = part == k
        chunk = PointCloud(points=whole.points[sel], colors=whole.colors[sel], normals=whole.normals[sel])
        if k < 2:
            store.append(chunk)
        else:
            store = store.with_chunk(chunk)
    assert store.chunk_count == 3 and len(list((tmp_path / "chunks").glob("chunk_*.npz"))) == 2
    lf = LocalFrame(crs="EPSG:32633", origin=np.array([533000.0, 5213000.0, 350.0]))
    a = build_preview(whole, None, lf)
    b = build_preview(store, None, lf)
    assert a.dsm.transform == b.dsm.transform
    np.testing.assert_array_equal(a.dsm.data, b.dsm.data)
    np.testing.assert_array_equal(a.ortho.data, b.ortho.data)
    assert (a.ortho.data[3] == 255).sum() > 1000


def test_live_preview_draws_released_points_once(tmp_path: Path) -> None:
    """Kept between previews, the mosaic draws each released chunk once and redraws only the live
    part, with the same result as a preview drawn from scratch; a georeferencing that moves the
    drawn points by more than half a cell redraws everything."""
    views = box_views(24, 12.0, 192, Similarity(), y0=-140.0)
    registry = load_registry()
    impl = registry.get("fuser", "tsdf").impl
    fuser = registry.create("fuser", "tsdf", impl.params_type(release_distance=60.0, release_after=0,
                                                              release_batch=32), StageContext(out_dir=tmp_path))
    lf = LocalFrame(crs="EPSG:32633", origin=np.array([533000.0, 5213000.0, 350.0]))
    mosaic = PreviewMosaic()
    compared = 0
    for k, v in enumerate(views):
        fuser.integrate(v)
        if k % 3 != 2:
            continue
        snap = fuser.snapshot()
        a, b = mosaic.build(snap, None, lf), build_preview(snap, None, lf)
        assert a.dsm.transform == b.dsm.transform
        np.testing.assert_array_equal(a.dsm.data, b.dsm.data)
        np.testing.assert_array_equal(a.ortho.data, b.ortho.data)
        compared += snap.settled > 0
    assert compared >= 3 and mosaic.redraws == 1  # released chunks were reused, never redrawn
    cell = a.report["preview"]["cell_m"]
    small = Similarity(t=np.array([0.2 * cell, 0.0, 0.0]))
    mosaic.build(snap, small, lf)
    assert mosaic.redraws == 1
    big = Similarity(R=Rotation.from_euler("z", 2.0, degrees=True).as_matrix())
    a, b = mosaic.build(snap, big, lf), build_preview(snap, big, lf)
    assert mosaic.redraws == 2
    np.testing.assert_array_equal(a.dsm.data, b.dsm.data)


def test_preview_rewrite_is_atomic(tmp_path: Path) -> None:
    """A reader polling the previews during rewrites always opens a complete file."""
    views = box_views(4, 15.0, 192, Similarity())
    registry = load_registry()
    fuser = registry.create("fuser", "tsdf", registry.get("fuser", "tsdf").impl.params_type(), None)
    lf = LocalFrame(crs="EPSG:32633", origin=np.array([533000.0, 5213000.0, 350.0]))
    fuser.integrate(views[0])
    write_previews(tmp_path, fuser.snapshot(), None, lf)
    clouds = []
    for v in views[1:]:
        fuser.integrate(v)
        clouds.append(fuser.snapshot())
    stop = threading.Event()
    errors: list[str] = []
    reads = [0]

    def reader() -> None:
        while not stop.is_set():
            for name in PREVIEW_FILES:
                try:
                    with rasterio.open(tmp_path / name) as ds:
                        data = ds.read()
                        assert data.shape == (ds.count, ds.height, ds.width)
                        if name == "preview_dsm.tif":
                            assert (data != ds.nodata).any()
                    reads[0] += 1
                except Exception as exc:
                    errors.append(f"{name}: {type(exc).__name__}: {exc}")

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(3):
            for cloud in clouds:
                write_previews(tmp_path, cloud, None, lf)
    finally:
        stop.set()
        t.join()
    assert not errors, errors[:3]
    assert reads[0] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(PREVIEW_FILES)  # no temporary files left
    for name in PREVIEW_FILES:
        assert cog_validate(str(tmp_path / name))[0]
    with rasterio.open(tmp_path / "preview_dsm.tif") as ds:
        assert ds.crs.to_epsg() == 32633 and ds.tags()["ZEDMAP_PREVIEW"]


def test_runner_preview_hook(tmp_path: Path) -> None:
    """The runner writes previews every ``preview_every`` fused maps, only in live mode, one at a time,
    and after one the next waits as long as that one took (a pause's does not). The preview
    thread is replaced by a direct call here; test_preview_thread runs the real one."""
    from zedmap_gis.pipeline.fusion import Fusion
    from zedmap_gis.pipeline.previews import LivePreviews
    from zedmap_gis.pipeline.scheduler import MapCounts

    views = box_views(3, 15.0, 128, Similarity())
    registry = load_registry()
    fuser = registry.create("fuser", "tsdf", registry.get("fuser", "tsdf").impl.params_type(), None)
    events: list[str] = []
    counts = MapCounts()
    lf = LocalFrame(crs=None, origin=np.zeros(3), georeferenced=False, metric=True)
    previews = LivePreviews(tmp_path, Fusion(lambda: fuser), counts, lambda: None, lambda: lf,
                            SimpleNamespace(products=SimpleNamespace(preview_every=2, dsm_cell=0.0)),
                            log=lambda event, **kw: events.append(event))
    previews._start = previews._job  # no preview thread
    for v in views:
        fuser.integrate(v)
        counts.done += 1
        previews.maybe_write()
        assert not (tmp_path / "preview_dsm.tif").exists()  # not live: nothing written
    previews.enabled = True
    counts.done = 1
    previews.maybe_write()
    assert not (tmp_path / "preview_dsm.tif").exists()  # 1 < preview_every
    counts.done = 2
    with previews.lock:  # another thread is writing one: this one leaves it
        previews.maybe_write()
    assert not (tmp_path / "preview_dsm.tif").exists()
    previews.maybe_write()
    assert (tmp_path / "preview_dsm.tif").is_file() and (tmp_path / "preview_ortho.tif").is_file()
    assert events == ["preview_written"]
    previews.maybe_write()  # same count: no rewrite
    assert events == ["preview_written"]
    # A pause asked for a preview once 3 maps are fused, though 3 // preview_every is still 1.
    previews.due_at = 3
    previews.maybe_write()
    assert events == ["preview_written"]  # the third map is not fused yet
    counts.done = 3
    previews.maybe_write()
    assert events == ["preview_written"] * 2 and previews.due_at is None
    previews.maybe_write()
    assert events == ["preview_written"] * 2
    # Due by count, but the last preview ended less than PREVIEW_REST times its duration ago: it waits.
    counts.done = 4
    assert previews.not_before > time.monotonic()
    previews.maybe_write()
    assert events == ["preview_written"] * 2
    previews.not_before = time.monotonic() - 1.0
    previews.maybe_write()
    assert events == ["preview_written"] * 3
    assert not previews.lock.locked()
    previews.finished = True  # the run writes its products: no more previews
    counts.done, previews.not_before = 6, 0.0
    previews.maybe_write()
    assert events == ["preview_written"] * 3


def test_preview_thread_lets_the_fusing_thread_go_on(tmp_path: Path) -> None:
    """A due preview is written on the runner's preview thread: the thread that fused the map
    returns at once; one that comes due meanwhile is left to that thread; the run waits for
    it before writing its products."""
    from zedmap_gis.pipeline.previews import LivePreviews
    from zedmap_gis.pipeline.scheduler import MapCounts

    started, release = threading.Event(), threading.Event()
    events: list[str] = []

    def slow_preview() -> None:
        started.set()
        release.wait(10)
        events.append(threading.current_thread().name)

    counts = MapCounts(done=1)
    previews = LivePreviews(tmp_path, object(), counts, lambda: None, lambda: None,
                            SimpleNamespace(products=SimpleNamespace(preview_every=1)), log=lambda event, **kw: None)
    previews.enabled = True
    previews._write = slow_preview
    t = time.monotonic()
    previews.maybe_write()
    assert started.wait(5) and time.monotonic() - t < 5  # returned while the preview runs
    counts.done = 2
    previews.maybe_write()  # being written: left to the preview thread
    assert events == []
    release.set()
    previews.stop()
    assert events and all(name.startswith("zedmap-preview") for name in events)
    assert not previews.lock.locked()


def test_plugins_registered() -> None:
    registry = load_registry()
    assert "tsdf" in registry.names("fuser")
    assert {"cog", "laz", "geojson"} <= set(registry.names("writer"))


def test_depth_records_round_trip(tmp_path: Path) -> None:
    """Products read the depth maps the runner saved (model frame, scaled by the georef)."""
    dm = box_views(1, 1.0, 64, GEOREF)[0]
    save_depth(tmp_path / "d.npz", dm)
    back = load_depth(tmp_path / "d.npz")
    view = local_view(back, GEOREF)
    assert np.allclose(view.depth[np.isfinite(view.depth)], (dm.depth * GEOREF.s)[np.isfinite(dm.depth)], atol=1e-4)
    assert np.allclose(view.C, GEOREF.apply(dm.pose.C[None])[0])


def test_localized_members_keep_their_pnp_pose_in_the_products() -> None:
    """A cluster member posed by PnP on its window's tie-points is ``localized`` and keeps
    that pose (georeferenced) in the products; an adjusted pose wins over it, and a
    member without one stays a pose-less ``member``."""
    from zedmap_gis.products.cameras import frame_status, local_poses

    def pose(x: float) -> Pose:
        return Pose(R=rotation_from_ypr(0.0, -90.0, 0.0), C=np.array([x, 0.0, 50.0]))

    ok = BAStats(backend="scipy", converged=True)
    w0 = WindowResult(cluster=0, poses={0: pose(0), 1: pose(10), 2: pose(20)}, stats=ok,
                      points=np.zeros((0, 3)), localized={3: pose(30.5)})
    # The next window re-adjusts frame 3 (which wins over its PnP pose); 5 stays localized.
    w1 = WindowResult(cluster=1, poses={2: pose(20), 3: pose(30), 4: pose(40)}, stats=ok,
                      points=np.zeros((0, 3)), fixed=[2], localized={5: pose(50.2)})
    clusters = [Cluster(id=0, frames=[0, 1, 2, 3], window=[0, 1, 2], middle=1),
                Cluster(id=1, frames=[4, 5, 6], window=[2, 3, 4], middle=3)]
    frames = {i: Frame(index=i, path=Path(f"f{i}.jpg"), name=f"f{i}.jpg", width=100, height=80) for i in range(7)}
    georef = Similarity(s=2.0, t=np.array([100.0, 0.0, 0.0]))
    poses = local_poses([w0, w1], georef)
    assert sorted(poses) == [0, 1, 2, 3, 4, 5]
    assert np.allclose(poses[3].C, [160.0, 0.0, 100.0])  # the window's pose, georeferenced
    assert np.allclose(poses[5].C, [200.4, 0.0, 100.0])  # the PnP pose, georeferenced
    status = frame_status(frames, [w0, w1], clusters)
    assert status == {0: "window", 1: "window", 2: "anchor", 3: "window", 4: "window",
                      5: "localized", 6: "member"}
