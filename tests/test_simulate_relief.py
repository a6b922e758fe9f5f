"""Terrain with relief in the simulator: the ground, the objects on it, the markers, the true
DSM and ortho, the depth maps and the visibility all follow the analytic ground function."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.cli import main
from zedmap_gis.io import read_raster
from zedmap_gis.simulate import SimParams, generate_scene, simulate
from zedmap_gis.simulate import materials as M  # noqa: N812
from zedmap_gis.simulate.texture import lambert
from zedmap_gis.simulate.visibility import seen_completeness

RELIEF = 15.0
PARAMS = SimParams(frames=8, strips=2, width=640, height=480, seed=7, relief_m=RELIEF, markers=10,
                   altitude_m=70.0)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    return simulate(tmp_path_factory.mktemp("relief"), PARAMS, keep_scene=True)


def open_ground(scene) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the open-ground cells (no object stands there)."""
    return np.nonzero(np.isin(scene.material, (M.GRASS, M.MEADOW, M.SOIL)) & (scene.obj == 0))


def xy_of(scene, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = scene.grid
    return g.x0 + (c + 0.5) * g.cell, g.y1 - (r + 0.5) * g.cell


@pytest.mark.parametrize("relief", [0.0, 40.0])
def test_ground_is_the_terrain_function(relief: float) -> None:
    """The scene's open ground is the analytic function sampled at the cell centres, and the
    relief spans ``relief_m`` over the flight area (the markers' box), zero mean there."""
    p = SimParams(relief_m=relief, altitude_m=100.0, trees_per_ha=0.0, buildings_per_ha=2.0)
    bounds = (500000.0, 5200000.0, 500400.0, 5200300.0)
    inner = (500080.0, 5200060.0, 500320.0, 5200240.0)
    scene = generate_scene(bounds, 0.25, p, np.random.default_rng(2), inner=inner)
    field = scene.terrain
    r, c = open_ground(scene)
    x, y = xy_of(scene, r, c)
    err = np.abs(scene.heights[r, c] - field.height(x, y))
    # the cubic upsampling of the 2 m samples holds it to a centimetre or so (a millimetre per
    # metre of relief), but for the outer 3 m, where it extrapolates (the seam with the far
    # ground: a few centimetres)
    g = scene.grid
    x0, y0, x1, y1 = g.bounds
    edge = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])
    tol = 0.015 + 0.001 * relief
    assert err[edge > 3.0].max() < tol and np.percentile(err, 99) < 0.7 * tol
    assert err.max() < 0.1 + 0.003 * relief
    gx, gy = np.meshgrid(np.linspace(inner[0], inner[2], 300), np.linspace(inner[1], inner[3], 300))
    rel = field.relief(gx - field.origin[0], gy - field.origin[1])
    if relief == 0.0:
        assert np.all(rel == 0.0) and field.hills is None
        assert np.ptp(scene.heights[r, c]) < 1.2 * p.terrain_relief_m
        return
    assert np.ptp(rel) == pytest.approx(relief, rel=0.02)
    assert abs(rel.mean()) < 0.02 * relief
    # smooth hills and a slope, not cliffs: a few percent, at most about a third
    dz = np.hypot(*np.gradient(rel, gy[1, 0] - gy[0, 0], gx[0, 1] - gx[0, 0]))
    assert np.median(dz) > 0.02 and dz.max() < 0.35
    assert np.ptp(scene.heights[r, c]) > relief


def test_true_dsm_and_objects_stand_on_the_relief(flight) -> None:
    scene = flight.scene
    field = scene.terrain
    dsm = read_raster(flight.dsm).data[0]
    assert np.array_equal(dsm, scene.heights)
    r, c = open_ground(scene)
    x, y = xy_of(scene, r, c)
    assert np.abs(dsm[r, c] - field.height(x, y)).max() < 0.1
    assert np.percentile(np.abs(dsm[r, c] - field.height(x, y)), 99) < 0.02
    assert np.ptp(dsm[r, c]) > RELIEF  # the relief is in the true DSM
    for b in scene.buildings:
        if b.kind != "building":
            continue
        corners = b.corners()
        ground = field.height(corners[:, 0], corners[:, 1])
        # the foot is at the lowest ground of the footprint's box (north-up), the roof above
        gx, gy = np.meshgrid(np.linspace(corners[:, 0].min(), corners[:, 0].max(), 30),
                             np.linspace(corners[:, 1].min(), corners[:, 1].max(), 30))
        assert field.height(gx, gy).min() - 0.05 <= b.base_z <= ground.min() + 0.05
        assert b.top_z > ground.max()
    for t in scene.trees:
        assert t.ground_z == pytest.approx(float(field.height(t.x, t.y)), abs=0.05)
        assert t.top_z > t.ground_z + 4.0


def test_markers_follow_the_relief(flight) -> None:
    scene = flight.scene
    ground = [m for m in scene.markers if m.surface == "ground"]
    roofs = [m for m in scene.markers if m.surface == "roof"]
    assert len(ground) >= 4 and roofs
    for m in ground:
        assert m.z == pytest.approx(float(scene.terrain.height(m.x, m.y)), abs=0.05)
    z = np.array([m.z for m in ground])
    assert np.ptp(z) > 0.4 * RELIEF  # heights spread by the relief (flat: a few metres)
    buildings = {b.id: b for b in scene.buildings}
    for m in roofs:
        assert m.z == pytest.approx(buildings[m.building].top_z, abs=1e-3)
    lines = (flight.truth_dir / "markers.csv").read_text().splitlines()[1:]
    assert sorted(float(line.split(",")[3]) for line in lines) == pytest.approx(
        sorted(m.z for m in scene.markers), abs=1e-4)


def test_depth_and_visibility_follow_the_relief(flight) -> None:
    scene, cam = flight.scene, flight.camera
    g = scene.grid
    rng = np.random.default_rng(1)
    for name in flight.frame_names[:3]:
        pose = flight.poses[name]
        depth = np.load(flight.depth[name])
        iu, iv = rng.integers(0, cam.width, 3000), rng.integers(0, cam.height, 3000)
        X = (cam.pixel_rays(np.column_stack([iu, iv]).astype(float)) * depth[iv, iu, None]) @ pose.R + pose.C
        r, c = g.cell_of(X[:, 0], X[:, 1])
        # on a column top, or on the riser between two columns of the sloping ground (or a wall)
        pad = np.pad(scene.heights, 1, mode="edge")
        around = np.array([pad[r + 1 + dr, c + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
        assert np.all(X[:, 2] <= around.max(0) + 2e-3) and np.all(X[:, 2] >= around.min(0) - 2e-3)
        assert np.mean(np.abs(X[:, 2] - scene.heights[r, c]) < 2e-3) > 0.75
    # the true DSM seen by the frames is complete over what they see
    truth = read_raster(flight.dsm)
    cov = seen_completeness(truth, flight, flight.frame_names, cell=0.5)
    assert cov["completeness_of_seen"] > 0.995 and cov["seen_fraction_of_truth"] > 0.3


def test_ortho_shades_the_slopes(flight) -> None:
    """The true ortho (the shaded albedo) is brighter where the ground faces the sun."""
    scene = flight.scene
    ortho = read_raster(flight.ortho).data.astype(float).mean(axis=0)
    r, c = np.nonzero(scene.material == M.GRASS)
    pick = np.random.default_rng(0).choice(len(r), min(len(r), 200000), replace=False)
    r, c = r[pick], c[pick]
    x, y = xy_of(scene, r, c)
    e = 0.5
    dzdx = (scene.terrain.height(x + e, y) - scene.terrain.height(x - e, y)) / (2 * e)
    dzdy = (scene.terrain.height(x, y + e) - scene.terrain.height(x, y - e)) / (2 * e)
    inv = 1.0 / np.sqrt(dzdx**2 + dzdy**2 + 1)
    shade = np.array([lambert(a, b, cc, scene.sun) for a, b, cc in
                      zip(-dzdx * inv, -dzdy * inv, inv, strict=True)])
    assert np.ptp(shade) > 0.05
    assert np.corrcoef(shade, ortho[r, c])[0, 1] > 0.2


def test_cli_relief_and_rolling(tmp_path: Path) -> None:
    out = tmp_path / "s"
    rc = main(["simulate", str(out), "--frames", "2", "--strips", "1", "--width", "160", "--height",
               "120", "--relief", "12", "--relief-slope", "1", "--rolling", "0", "--markers", "0",
               "--no-depth", "-q", "--progress", "none"])
    assert rc == 0
    doc = json.loads((out / "truth" / "poses.json").read_text())
    params = doc["params"]
    assert (params["relief_m"], params["relief_slope"], params["terrain_relief_m"]) == (12.0, 1.0, 0.0)
    # a pure slope without rolling terrain: the DSM's open ground is a plane
    dsm = read_raster(out / "truth" / "dsm.tif")
    z = dsm.data[0]
    assert np.ptp(z) > 10.0
    assert math.isfinite(float(z.mean()))
