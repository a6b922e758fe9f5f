"""Quality metrics (paper Eq. 4 to 7), ``zedmap evaluate`` and the report / poses writers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from affine import Affine

from zedmap_gis.cli import main
from zedmap_gis.errors import ZedmapError
from zedmap_gis.io import read_laz, read_raster, write_cog, write_laz
from zedmap_gis.metrics import (
    cloud_to_cloud,
    compare_dsm,
    dsm_quality,
    evaluate_markers,
    hull_mask,
    local_std,
    nmad,
    parse_gcp_list,
    perfect_dsm,
    read_poses,
    separation_errors,
)
from zedmap_gis.metrics.cloud import subsample
from zedmap_gis.metrics.markers import PoseSet, triangulate
from zedmap_gis.model import BAStats, Cluster, Frame, LocalFrame, PointCloud, Pose, Products, Raster, WindowResult

BRIGHTON = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "brighton_beach"
CRS = "EPSG:32633"


def raster(z: np.ndarray, cell: float = 1.0, x0: float = 500000.0, y0: float = 5000000.0,
           nodata: float | None = -9999.0) -> Raster:
    """A north-up raster whose top-left corner is (x0, y0 + rows * cell)."""
    rows = z.shape[0]
    return Raster(np.asarray(z, dtype=np.float32)[None], Affine(cell, 0, x0, 0, -cell, y0 + rows * cell), CRS,
                  nodata)


# --------------------------------------------------------------------------
# Eq. 5 to 7
# --------------------------------------------------------------------------
def test_nmad_hand_values():
    # median 3, |h - 3| = 2, 1, 0, 1, 7 -> median 1
    assert nmad(np.array([1.0, 2.0, 3.0, 4.0, 10.0])) == pytest.approx(1.4826)
    assert math.isnan(nmad(np.array([])))


def test_dsm_quality_hand_computed_with_nodata():
    z = np.array([[1.0, 2.0, 3.0],
                  [4.0, np.nan, -9999.0],
                  [5.0, 6.0, 7.0]])
    q = dsm_quality(raster(z), area="extent", min_valid=4)
    h = np.array([1, 2, 3, 4, 5, 6, 7], float)  # NaN and the nodata value are not heights
    assert q["n_valid"] == 7 and q["n_area"] == 9
    assert q["coverage"] == pytest.approx(7 / 9)
    assert q["std"] == pytest.approx(2.0)  # population std of 1..7
    assert q["nmad"] == pytest.approx(1.4826 * 2.0)  # median 4, |h - 4| = 3 2 1 0 1 2 3
    assert q["median"] == 4.0 and q["mean"] == pytest.approx(h.mean())
    assert q["cell_size"] == 1.0


def test_local_std_borders_and_min_valid():
    # 2 x 2 grid, 3 x 3 windows: outside cells count as invalid, every window sees all four.
    z = np.array([[1.0, 2.0], [3.0, 4.0]])
    valid = np.isfinite(z)
    assert np.all(np.isnan(local_std(z, valid, 3)))  # default min_valid 5 > 4 cells
    ls = local_std(z, valid, 3, min_valid=4)
    assert np.allclose(ls, math.sqrt(1.25))  # std of 1, 2, 3, 4
    q = dsm_quality(z, window=3, min_valid=4)
    assert q["mean_local_std"] == pytest.approx(math.sqrt(1.25)) and q["n_local"] == 4
    with pytest.raises(ZedmapError):
        local_std(z, valid, 4)


def test_local_std_matches_naive_loop():
    rng = np.random.default_rng(4)
    z = rng.normal(100.0, 3.0, (13, 11))
    z[rng.random(z.shape) < 0.25] = np.nan
    valid = np.isfinite(z)
    for k, mv in ((3, None), (5, 3)):
        got = local_std(z, valid, k, mv)
        need = k * k // 2 + 1 if mv is None else mv
        r = k // 2
        for i in range(z.shape[0]):
            for j in range(z.shape[1]):
                win = z[max(0, i - r): i + r + 1, max(0, j - r): j + r + 1]
                w = win[np.isfinite(win)]
                if valid[i, j] and w.size >= need:
                    assert got[i, j] == pytest.approx(w.std(), abs=1e-9)
                else:
                    assert np.isnan(got[i, j])
    # Row blocks with their halo give the same values as one block.
    assert np.allclose(local_std(z, valid, 5, block_rows=4), local_std(z, valid, 5), equal_nan=True)
    q = dsm_quality(z, window=5, min_valid=3)
    ls = local_std(z, valid, 5, 3)
    assert q["mean_local_std"] == pytest.approx(np.nanmean(ls))


def test_coverage_convex_hull_denominator():
    # Valid cells: the upper-left triangle r + c <= 3 of a 5 x 5 grid (10 cells). The hull of
    # their corners, (0, 0) (4, 0) (4, 1) (1, 4) (0, 4), is cut by x + y = 5, which holds the
    # centres of the inner r + c = 4 cells (1, 3) (2, 2) (3, 1); (0, 4) and (4, 0) are outside.
    r, c = np.mgrid[0:5, 0:5]
    z = np.where(r + c <= 3, 10.0, np.nan)
    hull = hull_mask(np.isfinite(z))
    assert hull.sum() == 13 and np.all(hull == ((r + c <= 4) & (r < 4) & (c < 4)))
    q = dsm_quality(raster(z))
    assert q["coverage"] == pytest.approx(10 / 13)
    assert dsm_quality(raster(z), area="extent")["coverage"] == pytest.approx(10 / 25)
    # A hole inside the block counts as missing.
    z2 = np.full((6, 6), 5.0)
    z2[2:4, 2:4] = np.nan
    assert dsm_quality(raster(z2))["coverage"] == pytest.approx(32 / 36)


# --------------------------------------------------------------------------
# Reference DSM
# --------------------------------------------------------------------------
def surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    z = 100 + 3 * np.sin(x / 7.0) + 2 * np.cos(y / 5.0)
    z = z + np.where((np.abs(x - 40) < 8) & (np.abs(y - 30) < 6), 10.0, 0.0)
    return z + np.where(np.hypot(x - 70, y - 60) < 5, 6.0, 0.0)


def surface_raster(n: int, cell: float, shift=(0.0, 0.0, 0.0)) -> Raster:
    rows, cols = np.mgrid[0:n, 0:n] + 0.5
    x = cols * cell
    y = (n - rows) * cell
    return raster(surface(x - shift[0], y - shift[1]) + shift[2], cell=cell, x0=500000.0, y0=5000000.0)


def test_reference_vertical_offset_rmse_nmad_exact():
    ref = surface_raster(60, 1.0)
    r, c = np.mgrid[0:60, 0:60]
    e = np.where((r + c) % 2 == 0, 0.1, -0.1)  # checkerboard noise, half +0.1, half -0.1
    est = Raster(ref.data + (0.5 + e)[None].astype(np.float32), ref.transform, CRS, -9999.0)
    for resampling in ("nearest", "bilinear"):
        res = compare_dsm(est, ref, align="vertical", resampling=resampling)
        assert res["offset"]["dz"] == pytest.approx(0.5, abs=1e-4)
        assert res["raw"]["rmse"] == pytest.approx(math.sqrt(0.26), abs=1e-4)
        assert res["aligned"]["rmse"] == pytest.approx(0.1, abs=1e-4)
        assert res["aligned"]["nmad"] == pytest.approx(0.14826, abs=1e-4)
        assert res["completeness"] == 1.0
    res = compare_dsm(est, ref, align="none")
    assert res["offset"]["dz"] == 0.0 and res["aligned"]["rmse"] == pytest.approx(math.sqrt(0.26), abs=1e-4)


def test_reference_completeness():
    ref = surface_raster(40, 1.0)
    # The estimate covers rows/cols 10..29 of the reference grid, with a 4 x 5 hole.
    sub = np.array(ref.data[0, 10:30, 10:30], dtype=np.float32)
    sub[5:9, 3:8] = -9999.0
    est = Raster(sub[None], Affine(1.0, 0, ref.transform.c + 10, 0, -1.0, ref.transform.f - 10), CRS, -9999.0)
    res = compare_dsm(est, ref, align="vertical", resampling="nearest")
    assert res["n_reference_in_area"] == 400
    assert res["completeness"] == pytest.approx((400 - 20) / 400)
    assert res["aligned"]["rmse"] == pytest.approx(0.0, abs=1e-4)


def test_reference_xyz_alignment_recovers_shift():
    ref = surface_raster(200, 0.5)
    est = surface_raster(200, 0.5, shift=(1.3, -0.7, 0.45))
    vert = compare_dsm(est, ref, align="vertical")
    res = compare_dsm(est, ref, align="xyz", max_shift=5.0)
    o = res["offset"]
    assert o["dx"] == pytest.approx(1.3, abs=0.05)
    assert o["dy"] == pytest.approx(-0.7, abs=0.05)
    assert o["dz"] == pytest.approx(0.45, abs=0.02)
    assert res["aligned"]["nmad"] < 0.02 < vert["aligned"]["nmad"]
    assert not res["search"]["at_limit"]


def test_reference_similarity_alignment_recovers_rotation_and_scale():
    # The estimate is the reference surface rotated by 1.2 deg about its centre, scaled by 1.01
    # (horizontally and vertically) and shifted: the georeferencing error of a GNSS-only run.
    n, cell = 200, 0.5
    rows, cols = np.mgrid[0:n, 0:n] + 0.5
    x, y = cols * cell, (n - rows) * cell
    cx, cy = x.mean(), y.mean()
    a, s, shift = math.radians(1.2), 1.01, (0.8, -0.4, 0.3)
    # est(x', y') = s * ref(x, y) + shift_z where (x', y') = c + s R (x - c) + shift_xy.
    u, v = (x - cx - shift[0]) / s, (y - cy - shift[1]) / s
    xr = cx + math.cos(a) * u + math.sin(a) * v
    yr = cy - math.sin(a) * u + math.cos(a) * v
    zc = float(np.median(surface(x, y)))
    est = raster(zc + s * (surface(xr, yr) - zc) + shift[2], cell=cell)
    ref = surface_raster(n, cell)
    xyz = compare_dsm(est, ref, align="xyz")
    sim = compare_dsm(est, ref, align="similarity")
    assert sim["search"]["rotation_deg"] == pytest.approx(1.2, abs=0.05)
    assert sim["search"]["scale"] == pytest.approx(1.01, abs=0.002)
    assert sim["aligned"]["nmad"] < 0.02 < xyz["aligned"]["nmad"]
    rig = compare_dsm(est, ref, align="rigid")
    assert rig["search"]["scale"] == 1.0 and rig["search"]["rotation_deg"] == pytest.approx(1.2, abs=0.1)


def test_reference_in_another_crs():
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    ref = surface_raster(100, 1.0)
    t = ref.transform
    dst_crs = "EPSG:32634"  # the neighbouring UTM zone: coordinates differ by hundreds of km
    T, w, h = calculate_default_transform(CRS, dst_crs, 100, 100, t.c, t.f - 100, t.c + 100, t.f, resolution=1.0)
    dst = np.full((h, w), -9999.0, np.float32)
    reproject(ref.data[0] + np.float32(0.3), dst, src_transform=t, src_crs=CRS, dst_transform=T, dst_crs=dst_crs,
              resampling=Resampling.bilinear, src_nodata=-9999.0, dst_nodata=-9999.0)
    res = compare_dsm(Raster(dst[None], T, dst_crs, -9999.0), ref, align="vertical")
    assert res["offset"]["dz"] == pytest.approx(0.3, abs=0.01)
    assert res["completeness"] > 0.95
    with pytest.raises(ZedmapError, match="CRS"):
        compare_dsm(Raster(ref.data, ref.transform, None, -9999.0), ref)


def test_reference_errors():
    ref = surface_raster(20, 1.0)
    far = raster(np.ones((5, 5)), x0=600000.0)
    with pytest.raises(ZedmapError, match="do not overlap"):
        compare_dsm(far, ref)
    with pytest.raises(ZedmapError, match="alignment"):
        compare_dsm(ref, ref, align="bogus")


def test_perfect_dsm_is_the_floor_of_the_comparison():
    """A flawless DSM on a coarser, offset grid: max-per-cell values, exact on flat ground, and a
    non-zero RMSE only from the cells that straddle the building's walls."""
    fine = 0.05
    z = np.zeros((400, 400))
    z[100:300, 120:260] = 10.0  # a 7 m x 10 m flat-roofed building, 10 m high
    ref = raster(z, cell=fine)
    coarse = 0.2
    like = raster(np.zeros((95, 95)), cell=coarse, x0=500000.0 + 0.37 * coarse, y0=5000000.0 + 0.21 * coarse)
    like.data[0, :3, :3] = -9999.0  # cells the estimate lacks stay empty
    p = perfect_dsm(ref, like)
    hp = p.data[0]
    assert np.all(hp[:3, :3] == -9999.0)
    valid = hp != -9999.0
    assert valid.sum() > 0.9 * hp.size
    assert set(np.unique(hp[valid])) <= {0.0, 10.0}
    # The roof appears at most one coarse cell larger than it is (max rule), never smaller.
    roof = (hp == 10.0).sum() * coarse**2
    assert 7.0 * 10.0 <= roof <= (7.0 + 2 * coarse) * (10.0 + 2 * coarse)
    # On the estimate's cells (the reference aggregated there by the same rule) a flawless
    # DSM scores exactly zero; at the fine reference's own cells, the bilinear sampling of
    # the coarse cells across the walls leaves an error on the edge cells only.
    c = compare_dsm(p, ref, align="none")
    assert c["cells"] == "estimate" and c["reference_aggregated"]
    assert c["aligned"]["rmse"] == 0.0 and c["completeness"] > 0.999  # the 3 x 3 corner cells
    assert all(b["rmse_m"] == 0.0 for b in c["by_step_distance"]) and c["by_step_distance"][0]["cells"] > 0
    a = compare_dsm(p, ref, align="none", aggregate_reference=False)["aligned"]
    assert a["nmad"] < 1e-6 and a["median"] == 0.0
    assert 0.5 < a["rmse"] < 5.0
    with pytest.raises(ZedmapError, match="share a CRS"):
        perfect_dsm(ref, Raster(like.data, like.transform, "EPSG:4326", -9999.0))


def _column_scene() -> tuple[Raster, Raster]:
    """A fine reference of flat-topped columns (0.05 m cells: blocks whose walls fall at every
    phase of a 0.17 m lattice) and the exact max-per-cell DSM of its surface on that lattice,
    made of dense surface samples (7 x 7 per column, the outer ones 0.1 % of a cell inside)."""
    from zedmap_gis.products.dsm import rasterize_max
    from zedmap_gis.products.grid import Grid

    fine, coarse = 0.05, 0.17
    z = np.zeros((300, 300))
    for i in range(10):
        z[20 + 27 * i:40 + 27 * i + i, 30 + i:150 + 3 * i] = 4.0 + i
    z[60:80, 200:240] = 10.0
    ref = raster(z, cell=fine)
    f = np.linspace(-0.499, 0.499, 7)
    fu, fv = np.meshgrid(f, f)
    rows, cols = np.mgrid[0:300, 0:300]
    x = 500000.0 + (cols[..., None] + 0.5 + fu.ravel()) * fine
    y = 5000000.0 + 300 * fine - (rows[..., None] + 0.5 + fv.ravel()) * fine
    pts = np.column_stack([x.ravel(), y.ravel(), np.repeat(z.ravel(), fu.size)])
    grid = Grid(x0=500000.0 + 0.37 * coarse, y1=5000000.0 + 300 * fine - 0.21 * coarse, cell=coarse,
                rows=85, cols=85)
    H, _ = rasterize_max(pts, grid)
    est = Raster(np.where(np.isfinite(H), H, -9999.0)[None].astype(np.float32), grid.transform, CRS, -9999.0)
    return ref, est


def test_column_reference_counts_every_column_a_cell_overlaps():
    """The simulator's truth is a field of flat-topped columns: the highest point of a coarser
    cell is the top of the highest column that overlaps it, however little. A DSM made of
    exact surface samples must score zero against it with the columns rule, and is never too
    high; the cell-centre rule misses roof slivers narrower than half a reference cell and
    calls the DSM too high there."""
    from dataclasses import replace

    ref, est = _column_scene()
    assert compare_dsm(ref, ref, align="none")["reference_surface"] == "points"  # untagged
    cols_ = compare_dsm(est, ref, align="none", surface="columns")
    assert cols_["reference_surface"] == "columns" and cols_["cells"] == "estimate"
    assert cols_["aligned"]["rmse"] == 0.0 and cols_["completeness"] == 1.0
    pts_ = compare_dsm(est, ref, align="none", surface="points")
    d = pts_["aligned"]
    assert d["rmse"] > 0.5 and d["max_abs"] >= 10.0
    assert pts_["by_step_distance"][0]["too_high_0.5m"] > 0.02  # the slivers, on the walls
    assert pts_["by_step_distance"][0]["too_low_0.5m"] == 0.0
    # The simulator's tag selects the rule; the floor stays zero under either rule.
    tagged = replace(ref, tags={"ZEDMAP_SURFACE": "columns"})
    assert compare_dsm(est, tagged, align="none")["aligned"]["rmse"] == 0.0
    for surface in ("points", "columns"):
        floor = compare_dsm(perfect_dsm(ref, est, surface=surface), ref, align="none", surface=surface)
        assert floor["aligned"]["rmse"] == 0.0
    # The path that moves the reference by an alignment gives the same cells: unmoved, and
    # moved by a shift onto a grid shifted by as much.
    from zedmap_gis.metrics.reference import reference_on_grid
    from zedmap_gis.products.grid import Grid

    grid = Grid.from_transform(est.transform, est.data.shape)
    moved_grid = Grid.from_transform(Affine.translation(0.06, -0.04) @ est.transform, est.data.shape)
    for surface in ("points", "columns"):
        fast = reference_on_grid(ref, grid, surface=surface)
        same = reference_on_grid(ref, grid, lambda x, y, z: (x, y, z), surface)
        moved = reference_on_grid(ref, moved_grid, lambda x, y, z: (x + 0.06, y - 0.04, z), surface)
        np.testing.assert_array_equal(same, fast)
        np.testing.assert_array_equal(moved, fast)
    with pytest.raises(ZedmapError, match="reference surface"):
        compare_dsm(est, ref, surface="pixels")


def _blocks_scene(fine: float, n: int, seed: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gently sloping ground (3 cm per 10 m) with 25 flat-roofed blocks of random size,
    height and orientation: cell centres (x, y) metres and heights (n x n)."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:n, 0:n] + 0.5
    x, y = cols * fine, (n - rows) * fine
    z = 100.0 + 0.003 * x - 0.002 * y
    for _ in range(25):
        cx, cy = rng.uniform(5, n * fine - 5, 2)
        a = rng.uniform(0, math.pi)
        hw, hh = rng.uniform(1.5, 5.0, 2)
        u = (x - cx) * math.cos(a) + (y - cy) * math.sin(a)
        v = -(x - cx) * math.sin(a) + (y - cy) * math.cos(a)
        z = np.where((np.abs(u) < hw) & (np.abs(v) < hh), np.maximum(z, 100.0 + rng.uniform(3, 12)), z)
    return x, y, z


def test_similarity_alignment_uses_the_height_steps_on_nearly_flat_ground():
    """A flawless max-per-cell DSM of a flat block, georeferenced with a rotation and a
    shift: on flat ground the heights barely constrain the horizontal alignment, the walls
    do. The alignment must be recovered to a fraction of a cell, and the aligned DSM then
    scores (almost) zero on its own cells."""
    from zedmap_gis.products.dsm import rasterize_max
    from zedmap_gis.products.grid import Grid

    fine, n, coarse = 0.05, 1200, 0.2
    x, y, z = _blocks_scene(fine, n)
    ref = raster(z, cell=fine)
    X, Y = x + 500000.0, y + 5000000.0
    cx, cy = X.mean(), Y.mean()
    a, shift = math.radians(1.3), (0.61, -0.87, 0.4)
    xe = cx + math.cos(a) * (X - cx) - math.sin(a) * (Y - cy) + shift[0]
    ye = cy + math.sin(a) * (X - cx) + math.cos(a) * (Y - cy) + shift[1]
    grid = Grid(x0=500000.0 + 0.37 * coarse, y1=5000000.0 + n * fine - 0.21 * coarse, cell=coarse,
                rows=int(n * fine / coarse) - 2, cols=int(n * fine / coarse) - 2)
    H, _ = rasterize_max(np.column_stack([xe.ravel(), ye.ravel(), z.ravel() + shift[2]]), grid)
    est = Raster(np.where(np.isfinite(H), H, -9999.0)[None].astype(np.float32), grid.transform, CRS, -9999.0)
    diff: list[Raster] = []
    res = compare_dsm(est, ref, align="rigid", difference=diff)
    assert res["cells"] == "estimate"
    assert res["search"]["rotation_deg"] == pytest.approx(1.3, abs=0.02)
    assert res["offset"]["dz"] == pytest.approx(0.4, abs=0.01)
    # Walls a cell off would leave errors of several metres on a few per cent of the cells.
    assert res["aligned"]["rmse"] < 0.5
    assert res["aligned"]["abs_p95"] < 0.05
    assert np.nanmedian(np.abs(diff[0].data[0])) < 1e-3
    bands = res["by_step_distance"]
    assert [b["band"] for b in bands] == ["on a step", "next cell", "farther"]
    assert sum(b["share_of_cells"] for b in bands) == pytest.approx(1.0)
    assert sum(b["share_of_squared_error"] for b in bands) == pytest.approx(1.0)
    assert 0.0 < bands[0]["share_of_cells"] < 0.2  # the walls of 25 blocks
    assert bands[2]["rmse_m"] < 0.05 < bands[0]["rmse_m"]  # what error is left sits on the walls


# --------------------------------------------------------------------------
# GCP lists
# --------------------------------------------------------------------------
def test_gcp_list_parsing(tmp_path):
    p = tmp_path / "gcp_list.txt"
    p.write_text(
        "# markers of the test site\n"
        "WGS84 UTM 33N\n"
        "533419.06 5213020.29 348.22 195.0 61.8 IMG_1.JPG GCP01\n"
        "533419.06 5213020.29 348.22 10.5 20.5 IMG_2.JPG GCP01  # second sighting\n"
        "\n"
        "533411.50 5213017.40 348.28 166.6 72.7 IMG_1.JPG\n"
        "533411.50 5213017.40 348.28 100.0 70.0 IMG_3.JPG extra_field ignored\n",
        encoding="utf-8",
    )
    g = parse_gcp_list(p)
    assert g.crs == "EPSG:32633"
    assert len(g.observations) == 4
    assert set(g.markers) == {"GCP01", "533411.500_5213017.400_348.280", "extra_field"}
    assert g.observations[1].line == 4 and g.observations[1].image == "IMG_2.JPG"
    assert np.allclose(g.observations[1].uv, [10.5, 20.5])
    s = tmp_path / "south.txt"
    s.write_text("WGS84 UTM 56S\n1 2 3 4 5 a.jpg m\n")
    assert parse_gcp_list(s).crs == "EPSG:32756"
    e = tmp_path / "epsg.txt"
    e.write_text("+proj=utm +zone=15 +datum=WGS84 +units=m +no_defs\n1 2 3 4 5 a.jpg m\n")
    assert parse_gcp_list(e).crs == "EPSG:32615"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("EPSG:32633\n1 2 3 4 5 a.jpg m\n1 2 3 4 b.jpg\n", "line 3: expected"),
        ("EPSG:32633\n# c\n1 2 x 4 5 a.jpg m\n", "line 3: the first five fields must be numbers"),
        ("NOT A CRS AT ALL\n1 2 3 4 5 a.jpg m\n", "line 1: unknown CRS"),
        ("EPSG:32633\n1 2 3 4 5 a.jpg m\n9 2 3 4 5 b.jpg m\n", "line 3: marker 'm' has coordinates"),
        ("# only comments\n", "empty"),
    ],
)
def test_gcp_list_errors_name_file_and_line(tmp_path, text, match):
    p = tmp_path / "bad_gcp.txt"
    p.write_text(text)
    with pytest.raises(ZedmapError, match=match) as exc:
        parse_gcp_list(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_gcp_list_missing(tmp_path):
    with pytest.raises(ZedmapError, match="not found"):
        parse_gcp_list(tmp_path / "nope.txt")


# --------------------------------------------------------------------------
# Eq. 4 with the simulator's truth
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from zedmap_gis.simulate import SimParams, simulate

    out = tmp_path_factory.mktemp("sim")
    return simulate(out, SimParams(frames=6, strips=1, width=320, height=240, seed=1, markers=12,
                                   write_depth=False))


def test_separation_errors_hand_values():
    ref = {"a": np.array([0.0, 0.0, 0.0]), "b": np.array([3.0, 4.0, 2.0]), "c": np.array([0.0, 0.5, 0.2])}
    est = {"a": np.array([0.0, 0.0, 0.0]), "b": np.array([3.3, 4.4, 2.1]), "c": np.array([0.0, 0.5, 0.2])}
    s = separation_errors(est, ref, min_separation=1.0)
    ab = next(p for p in s["pairs"] if (p["a"], p["b"]) == ("a", "b"))
    assert ab["ref_xy"] == pytest.approx(5.0) and ab["est_xy"] == pytest.approx(5.5)
    assert ab["err_xy"] == pytest.approx(0.5) and ab["rel_xy"] == pytest.approx(10.0)
    assert ab["err_z"] == pytest.approx(0.1) and ab["rel_z"] == pytest.approx(5.0)
    ac = next(p for p in s["pairs"] if (p["a"], p["b"]) == ("a", "c"))
    assert ac["rel_xy"] is None and ac["rel_z"] is None  # 0.5 m and 0.2 m < 1 m
    assert s["n_pairs"] == 3 and s["skipped_rel_xy"] == 1 and s["skipped_rel_z"] == 1


def test_triangulate_exact_two_views():
    X = np.array([1.0, 2.0, 0.5])
    from zedmap_gis.geometry import rotation_from_ypr

    poses = [Pose(rotation_from_ypr(0, -90), np.array([0.0, 0.0, 50.0])),
             Pose(rotation_from_ypr(10, -80), np.array([8.0, 1.0, 51.0]))]
    rays = []
    for p in poses:
        q = p.R @ (X - p.C)
        rays.append(q[:2] / q[2])
    rays = np.array(rays)
    Xe, res = triangulate(rays, poses)
    assert np.linalg.norm(Xe - X) < 1e-6 and res.shape == (2, 2) and np.abs(res).max() < 1e-9
    # 1e-4 (5 mm at 50 m) of noise in one view: about 5 mm x 6 (height / baseline) in depth.
    Xn, res = triangulate(rays + np.array([[1e-4, 0.0], [0.0, 0.0]]), poses)
    assert np.linalg.norm(Xn - X) < 0.05 and np.abs(res).max() < 1e-4


def test_markers_with_exact_poses_and_scale_error(sim):
    gcp = parse_gcp_list(sim.gcp_list)
    poses = read_poses(sim.poses_json)  # the simulator's truth/poses.json
    res = evaluate_markers(gcp, poses)
    assert res["n_measured"] >= 3
    for v in res["markers"].values():
        if v["status"] == "measured":
            assert np.linalg.norm(v["error"]) < 0.01 and v["reprojection_px"] < 0.05
        else:
            assert v["n_views"] < 2 and "reason" in v
    s = res["separations"]
    assert s["mean_err_xy"] < 0.005 and s["mean_err_z"] < 0.005
    assert s["mean_rel_xy"] < 0.05
    # 1 % scale error of the camera positions about their centroid -> 1 % separation errors.
    centre = np.mean([f.pose.C for f in poses.frames.values()], axis=0)
    for f in poses.frames.values():
        f.pose = Pose(f.pose.R, centre + 1.01 * (f.pose.C - centre))
    s = evaluate_markers(gcp, poses)["separations"]
    assert s["mean_rel_xy"] == pytest.approx(1.0, abs=0.05)
    if s["n_rel_z"]:
        assert s["mean_rel_z"] == pytest.approx(1.0, abs=0.1)


def test_marker_observation_outside_its_image_is_not_used(sim, tmp_path):
    """An observation measured on a resized copy (pixels beyond the image) is left out and
    named in a warning; the marker's other views still measure it."""
    gcp = parse_gcp_list(sim.gcp_list)
    poses = read_poses(sim.poses_json)
    counts = {k: sum(o.name == k for o in gcp.observations) for k in gcp.markers}
    name = max(counts, key=counts.get)
    assert counts[name] >= 3
    lines = sim.gcp_list.read_text().splitlines()
    out, done = [], False
    for line in lines:
        parts = line.split()
        if not done and len(parts) >= 7 and parts[6] == name:
            parts[3] = str(float(parts[3]) * 3.0 + 400.0)  # beyond the 320-pixel-wide frame
            line, done = " ".join(parts), True
        out.append(line)
    bad = tmp_path / "gcp_resized.txt"
    bad.write_text("\n".join(out) + "\n")
    res = evaluate_markers(parse_gcp_list(bad), poses)
    rec = res["markers"][name]
    assert rec["status"] == "measured" and rec["n_views"] == counts[name] - 1
    assert len(rec["outside_image"]) == 1 and np.linalg.norm(rec["error"]) < 0.01
    assert any("outside their image" in w and name in w and "resized" in w for w in res["warnings"])
    assert not any("outside" in w for w in evaluate_markers(gcp, poses)["warnings"])


def test_markers_unmeasured_without_poses(sim):
    gcp = parse_gcp_list(sim.gcp_list)
    empty = PoseSet(crs=sim.crs, frames={})
    res = evaluate_markers(gcp, empty)
    assert res["n_measured"] == 0 and len(res["unmeasured"]) == len(gcp.markers)
    assert res["separations"]["n_pairs"] == 0


# --------------------------------------------------------------------------
# Cloud to cloud
# --------------------------------------------------------------------------
def synthetic_cloud(n: int = 120, spacing: float = 0.1) -> np.ndarray:
    g = np.arange(n) * spacing
    x, y = np.meshgrid(g, g)
    z = 0.3 * np.sin(x) + 0.2 * np.cos(1.3 * y) + np.where((np.abs(x - 6) < 2) & (np.abs(y - 6) < 2), 2.0, 0.0)
    return np.column_stack([x.ravel() + 500000.0, y.ravel() + 5000000.0, z.ravel() + 200.0])


def test_cloud_to_cloud_shifted_copy():
    ref = synthetic_cloud()
    shift = np.array([0.03, -0.02, 0.5])
    est = ref + shift
    raw = cloud_to_cloud(est, ref, align="none")
    assert raw["raw"]["median"] > 0.3
    assert raw["vertical_offset"] == pytest.approx(0.5, abs=0.02)
    vert = cloud_to_cloud(est, ref, align="vertical")
    assert vert["offset"]["dz"] == pytest.approx(0.5, abs=0.02)
    assert vert["aligned"]["median"] < 0.05
    xyz = cloud_to_cloud(est, ref, align="xyz")
    o = xyz["offset"]
    assert [o["dx"], o["dy"], o["dz"]] == pytest.approx(shift.tolist(), abs=0.01)
    assert xyz["aligned"]["median"] < 0.005
    self_cmp = cloud_to_cloud(ref, ref)
    assert self_cmp["raw"]["max"] == 0.0 and self_cmp["vertical_offset"] == 0.0
    # Points where the reference has no data are counted, not measured.
    outside = ref[:1000] + np.array([50.0, 0.0, 0.0])
    part = cloud_to_cloud(np.vstack([ref, outside]), ref, max_points=10**6)
    assert part["overlap_fraction"] == pytest.approx(len(ref) / (len(ref) + 1000))
    assert part["raw"]["max"] == 0.0 and part["n_overlap"] == len(ref)
    with pytest.raises(ZedmapError, match="do not overlap"):
        cloud_to_cloud(outside, ref)


def test_subsample_is_deterministic():
    pts = np.zeros((1000, 3))
    a, b = subsample(pts, 100, seed=3), subsample(pts, 100, seed=3)
    assert np.array_equal(a, b) and len(a) == 100 and np.all(np.diff(a) > 0)


@pytest.mark.skipif(not (BRIGHTON / "reference_model.laz").is_file(), reason="../shared/data not mounted")
def test_brighton_reference_cloud_self_comparison():
    from pyproj import CRS as PCRS

    pts, rgb, crs = read_laz(BRIGHTON / "reference_model.laz")
    assert pts.shape == (940_393, 3) and rgb is not None
    assert PCRS.from_user_input(crs).to_epsg() == 32615
    assert 150 < pts[:, 2].min() < pts[:, 2].max() < 175
    est = pts[subsample(pts, 20_000, seed=7)]
    res = cloud_to_cloud(est, pts, max_points=20_000)
    assert res["raw"]["median"] == 0.0 and res["raw"]["max"] == 0.0
    assert res["vertical_offset"] == 0.0
    assert 0.0 < res["reference_spacing"] < 0.5


# --------------------------------------------------------------------------
# zedmap evaluate
# --------------------------------------------------------------------------
def test_cli_evaluate_json(tmp_path, capsys, sim):
    ref = surface_raster(60, 1.0)
    est = Raster(ref.data + np.float32(0.25), ref.transform, CRS, -9999.0)
    ref_p, est_p = write_cog(tmp_path / "ref.tif", ref), write_cog(tmp_path / "est.tif", est)
    cloud = synthetic_cloud(60)
    write_laz(tmp_path / "ref.laz", cloud, crs=CRS)
    write_laz(tmp_path / "est.laz", cloud + np.array([0.0, 0.0, 0.2]), crs=CRS)
    out = tmp_path / "quality.json"
    rc = main(["evaluate", str(est_p), "--reference", str(ref_p), "--markers", str(sim.gcp_list),
               "--run", str(sim.poses_json), "--reference-cloud", str(tmp_path / "ref.laz"),
               "--cloud", str(tmp_path / "est.laz"), "--json", "-o", str(out)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res == json.loads(out.read_text())
    assert res["quality"]["coverage"] == 1.0 and res["quality"]["window"] == 3
    assert res["reference"]["offset"]["dz"] == pytest.approx(0.25, abs=1e-4)
    assert res["reference"]["aligned"]["rmse"] == pytest.approx(0.0, abs=1e-4)
    # Same grid, smooth surface: a flawless DSM matches the reference exactly.
    assert res["reference"]["floor"]["status"] == "ok"
    assert res["reference"]["floor"]["aligned"]["rmse"] == pytest.approx(0.0, abs=1e-4)
    assert res["markers"]["n_measured"] >= 3 and res["markers"]["separations"]["mean_err_xy"] < 0.005
    assert res["cloud"]["vertical_offset"] == pytest.approx(0.2, abs=0.002)
    # The human table.
    assert main(["evaluate", str(est_p), "--reference", str(ref_p)]) == 0
    text = capsys.readouterr().out
    assert "coverage" in text and "NMAD" in text and "completeness" in text and "flawless DSM" in text


def test_cli_evaluate_reference_surface(tmp_path, capsys):
    """``--reference-surface``: auto reads the reference's ZEDMAP_SURFACE tag (the simulator's);
    points and columns can be forced; the table says which rule was used."""
    ref, est = _column_scene()
    ref.tags = {"ZEDMAP_SURFACE": "columns"}
    ref_p, est_p = write_cog(tmp_path / "ref.tif", ref), write_cog(tmp_path / "est.tif", est)
    for surface, rmse_zero in (("auto", True), ("columns", True), ("points", False)):
        assert main(["evaluate", str(est_p), "--reference", str(ref_p), "--align", "none",
                     "--reference-surface", surface, "--json"]) == 0
        r = json.loads(capsys.readouterr().out)["reference"]
        assert r["reference_surface"] == ("columns" if surface == "auto" else surface)
        assert (r["aligned"]["rmse"] == 0.0) == rmse_zero
        assert r["floor"]["aligned"]["rmse"] == 0.0
    assert main(["evaluate", str(est_p), "--reference", str(ref_p)]) == 0
    assert "reference as columns" in capsys.readouterr().out


def test_cli_evaluate_errors(tmp_path, capsys):
    missing = tmp_path / "missing.tif"
    assert main(["evaluate", str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and err.count("\n") == 1
    not_raster = tmp_path / "notes.tif"
    not_raster.write_text("hello")
    assert main(["evaluate", str(not_raster)]) == 2
    assert str(not_raster) in capsys.readouterr().err
    ok = write_cog(tmp_path / "ok.tif", surface_raster(10, 1.0))
    assert main(["evaluate", str(ok), "--markers", "x.txt"]) == 2
    assert "--run" in capsys.readouterr().err
    assert main(["evaluate", str(ok), "--reference", str(tmp_path / "nope.tif")]) == 2
    assert "nope.tif" in capsys.readouterr().err
    assert main(["evaluate", str(ok), "--markers", str(tmp_path / "g.txt"), "--run", str(tmp_path)]) == 2
    assert "g.txt" in capsys.readouterr().err


# --------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------
def products_from_sim(sim) -> Products:
    """Products whose poses are the simulator's truth, with a DSM, an ortho and BA windows."""
    origin = np.array([round(sim.takeoff[0], -2), round(sim.takeoff[1], -2), round(sim.takeoff[2])])
    lf = LocalFrame(crs=sim.crs, origin=origin)
    frames, poses = [], {}
    for i, name in enumerate(sim.frame_names):
        pose = sim.poses[name]
        frames.append(Frame(path=sim.images_dir / name, name=name, width=sim.camera.width,
                            height=sim.camera.height, camera=sim.camera, index=i,
                            position=pose.C - origin + 0.5))
        poses[i] = Pose(pose.R, pose.C - origin)
    rng = np.random.default_rng(0)
    ids = sorted(poses)
    windows = [
        WindowResult(cluster=k, poses={i: poses[i] for i in ids[3 * k: 3 * k + 3]},
                     stats=BAStats("test", True, 12, 1.4, 0.3, 200, 600, 0.5),
                     points=np.zeros((200, 3)), residuals=rng.normal(0, 0.3, (600, 2)), camera=sim.camera,
                     fixed=[ids[3 * k]] if k else [])
        for k in range(2)
    ]
    clusters = [Cluster(id=k, frames=ids[3 * k: 3 * k + 3], window=ids[3 * k: 3 * k + 3], middle=ids[3 * k + 1])
                for k in range(2)]
    dsm = read_raster(sim.dsm, band=1)
    ortho = read_raster(sim.ortho)
    status = {i: "window" for i in ids}
    status[ids[3]] = "anchor"
    return Products(
        frame=lf, dsm=dsm, ortho=ortho, cloud=PointCloud(np.zeros((10, 3))), frames=frames, poses=poses,
        frame_status=status, clusters=clusters, windows=windows,
        report={"timings": {"ingest": {"seconds": 0.5, "calls": 6}, "ba": {"seconds": 2.0, "calls": 2}},
                "georef": {"status": "ok", "scale": 1.0}},
    )


def test_poses_writer_round_trip(tmp_path, sim):
    from zedmap_gis.plugins import load_registry
    from zedmap_gis.stages import StageContext

    products = products_from_sim(sim)
    registry = load_registry()
    writer = registry.create("writer", "poses", registry.get("writer", "poses").impl.params_type(),
                             StageContext(out_dir=tmp_path))
    (path,) = writer.write(products, tmp_path)
    assert path == tmp_path / "poses.json"
    ps = read_poses(tmp_path)
    assert ps.crs == sim.crs and len(ps.frames) == len(sim.frame_names)
    for name, pose in sim.poses.items():
        assert np.allclose(ps.frames[name].pose.C, pose.C, atol=1e-9)
        assert np.allclose(ps.frames[name].pose.R, pose.R)
        assert ps.frames[name].camera == sim.camera
    doc = json.loads(path.read_text())
    assert doc["frames"][3]["status"] == "anchor" and doc["georeferenced"] is True


def test_report_writer_json_and_html(tmp_path, sim):
    from zedmap_gis.plugins import load_registry
    from zedmap_gis.stages import StageContext

    products = products_from_sim(sim)
    registry = load_registry()
    ctx = StageContext(out_dir=tmp_path, config={"input": {"markers": str(sim.gcp_list)}})
    writer = registry.create("writer", "report", registry.get("writer", "report").impl.params_type(), ctx)
    paths = writer.write(products, tmp_path)
    assert {p.name for p in paths} == {"report.json", "report.html"}
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["format"] == "zedmap-report"
    q = rep["quality"]["dsm"]
    assert q["coverage"] == pytest.approx(dsm_quality(products.dsm)["coverage"]) and q["std"] > 0
    m = rep["quality"]["markers"]
    assert m["n_measured"] >= 3 and m["separations"]["mean_err_xy"] < 0.005
    assert rep["bundle_adjustment"]["summary"]["windows"] == 2
    assert rep["residuals"]["n"] == 1200 and rep["residuals"]["rmse"] == pytest.approx(0.3 * math.sqrt(2), rel=0.1)
    assert rep["timings"]["ba"]["seconds"] == 2.0 and rep["run"]["georef"]["status"] == "ok"
    assert set(rep["figures"]) == {"dsm_hillshade", "ortho_preview", "flight_track", "residual_histogram",
                                   "stage_timings"}
    page = (tmp_path / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 5
    for name in rep["figures"]:
        assert f'id="{name}"' in page
    assert "Eq. 4" in page and "NMAD" in page
    # Without markers or a DSM the report is still written.
    bare = Products(frame=products.frame, frames=products.frames, report={})
    writer = registry.create("writer", "report", registry.get("writer", "report").impl.params_type(),
                             StageContext(out_dir=tmp_path / "bare"))
    writer.write(bare, tmp_path / "bare")
    rep = json.loads((tmp_path / "bare" / "report.json").read_text())
    assert rep["quality"]["dsm"] is None and rep["quality"]["markers"]["status"] == "not configured"


def test_cli_evaluate_area_polygon(tmp_path, capsys):
    from pyproj import Transformer

    z = surface_raster(40, 1.0)
    z.data[0, :, 20:] = -9999.0  # the eastern half is empty
    dsm = write_cog(tmp_path / "half.tif", z)
    t = z.transform
    # The whole raster extent as a WGS84 polygon: coverage over it is one half.
    tr = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    x0, y1 = t.c, t.f
    x1, y0 = t.c + 40, t.f - 40
    ring = [list(tr.transform(x, y)) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))]
    area = tmp_path / "area.geojson"
    area.write_text(json.dumps({"type": "Feature", "properties": {},
                                "geometry": {"type": "Polygon", "coordinates": [ring]}}))
    assert main(["evaluate", str(dsm), "--area", str(area), "--json"]) == 0
    q = json.loads(capsys.readouterr().out)["quality"]
    assert q["area"] == "given polygon" and q["coverage"] == pytest.approx(0.5, abs=0.03)
    assert main(["evaluate", str(dsm), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["quality"]["coverage"] == 1.0  # hull of the valid half
    assert main(["evaluate", str(dsm), "--area", "extent", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["quality"]["coverage"] == 0.5
    assert main(["evaluate", str(dsm), "--area", str(tmp_path / "none.geojson")]) == 2
    assert "none.geojson" in capsys.readouterr().err


def test_cli_evaluate_area_of_the_fused_footprints(tmp_path, capsys):
    """``--area footprints``: coverage over the union of the footprints of the frames whose depth
    maps were fused (cameras.geojson beside the DSM); other frames' footprints do not count."""
    from pyproj import Transformer

    z = surface_raster(40, 1.0)
    z.data[0, :, 20:] = -9999.0  # the eastern half is empty
    run = tmp_path / "run"
    run.mkdir()
    dsm = write_cog(run / "dsm.tif", z)
    t = z.transform
    tr = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)

    def footprint(x0: float, x1: float, depth_map: bool) -> dict:
        y0, y1 = t.f - 40, t.f
        ring = [list(tr.transform(x, y)) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))]
        return {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                "properties": {"kind": "footprint", "depth_map": depth_map}}

    features = [footprint(t.c, t.c + 40, True),            # the middle frame: the whole raster
                footprint(t.c + 20, t.c + 60, False)]      # a member frame (no depth map)
    (run / "cameras.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    assert main(["evaluate", str(dsm), "--area", "footprints", "--json"]) == 0
    q = json.loads(capsys.readouterr().out)["quality"]
    assert q["area"] == "union of the fused depth maps' ground footprints"
    assert q["coverage"] == pytest.approx(0.5, abs=0.03)
    features[0]["properties"]["depth_map"] = False  # no fused footprint at all
    (run / "cameras.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    assert main(["evaluate", str(dsm), "--area", "footprints"]) == 2
    assert "cameras.geojson" in capsys.readouterr().err
    (run / "cameras.geojson").unlink()
    assert main(["evaluate", str(dsm), "--area", "footprints"]) == 2
    assert "no cameras.geojson" in capsys.readouterr().err
