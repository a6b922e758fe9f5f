"""The ground two or more frames see, the fraction of it a DSM covers (``zedmap_gis.metrics.coverage``),
and the greedy cover of ``depth.frames = "cover"`` (:class:`zedmap_gis.depth.DepthCover`)."""

from __future__ import annotations

import numpy as np
import pytest
from affine import Affine
from shapely.geometry import box

from zedmap_gis.depth import DepthCover, depth_frames
from zedmap_gis.io.cog import read_raster
from zedmap_gis.metrics import GroundPlane, frame_footprint, multi_view_area, seen_ground_coverage
from zedmap_gis.metrics.heights import heights_of
from zedmap_gis.model import BAStats, CameraModel, Cluster, Pose, Raster, WindowResult

NADIR = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # x east, y south, z down


def test_multi_view_area_of_hand_made_polygons() -> None:
    a, b, c = box(0, 0, 10, 10), box(5, 0, 15, 10), box(20, 0, 30, 10)
    assert multi_view_area([a, b, c]).area == pytest.approx(50.0)  # A and B share 5 x 10; C alone
    assert multi_view_area([a, b, c], 1).area == pytest.approx(250.0)
    d = box(0, 5, 10, 15)
    # A n B (50) and A n D (50) overlap in B n D's 25: 75 seen twice or more.
    assert multi_view_area([a, b, d]).area == pytest.approx(75.0)
    assert multi_view_area([a]).is_empty and multi_view_area([]).is_empty
    with pytest.raises(Exception, match="min_views"):
        multi_view_area([a, b], 3)


def test_a_nadir_footprint_is_the_image_scaled_by_height_over_focal() -> None:
    cam = CameraModel(100, 80, 50.0, 50.0, 49.5, 39.5)
    fp = frame_footprint(Pose(NADIR, np.array([3.0, 4.0, 25.0])), cam, GroundPlane.horizontal(5.0))
    # 20 m above the ground: the border pixels 0..99 x 0..79 span 99 / 50 x 20 by 79 / 50 x 20 m.
    assert fp.bounds == pytest.approx((3 - 19.8, 4 - 15.8, 3 + 19.8, 4 + 15.8))
    assert fp.area == pytest.approx(39.6 * 31.6)
    assert frame_footprint(Pose(NADIR, np.array([0.0, 0.0, 4.0])), cam, GroundPlane.horizontal(5.0)) is None
    up = Pose(np.diag([1.0, 1.0, 1.0]), np.array([0.0, 0.0, 25.0]))  # looking at the sky
    assert frame_footprint(up, cam, GroundPlane.horizontal(5.0)) is None


def test_a_distorted_footprint_follows_the_corner_rays_of_opencv() -> None:
    import cv2

    cam = CameraModel(400, 300, 300.0, 300.0, 201.0, 148.0, k1=-0.12, k2=0.03, p1=0.001, p2=-0.0005)
    C = np.array([10.0, -5.0, 60.0])
    fp = frame_footprint(Pose(NADIR, C), cam, GroundPlane.horizontal(0.0))
    corners = np.array([[0.0, 0.0], [399.0, 0.0], [399.0, 299.0], [0.0, 299.0]])
    xn = cv2.undistortPoints(corners.reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    ground = np.column_stack([C[0] + 60.0 * xn[:, 0], C[1] - 60.0 * xn[:, 1]])  # camera y = south
    ring = np.asarray(fp.exterior.coords)
    for g in ground:
        assert np.min(np.linalg.norm(ring - g, axis=1)) < 1e-3
    # Barrel distortion: the corners reach farther than the pinhole's.
    pinhole = frame_footprint(Pose(NADIR, C), CameraModel(400, 300, 300.0, 300.0, 201.0, 148.0),
                              GroundPlane.horizontal(0.0))
    assert fp.area > pinhole.area


def test_a_tilted_plane_gives_the_same_footprint_area_as_the_rotated_scene() -> None:
    from scipy.spatial.transform import Rotation

    cam = CameraModel(100, 80, 50.0, 50.0, 49.5, 39.5)
    Q = Rotation.from_euler("xyz", [25.0, -40.0, 70.0], degrees=True).as_matrix()
    C = np.array([3.0, 4.0, 25.0])
    flat = frame_footprint(Pose(NADIR, C), cam, GroundPlane.horizontal(5.0))
    n = Q @ np.array([0.0, 0.0, 1.0])
    tilted = frame_footprint(Pose(NADIR @ Q.T, Q @ C), cam, GroundPlane.with_normal(n, 5.0))
    assert tilted.area == pytest.approx(flat.area, rel=1e-9)


def _views_per_point(poses: dict, cam: CameraModel, xy: np.ndarray, z: float) -> np.ndarray:
    """How many frames see each ground point: projected into every camera (distortion included)."""
    count = np.zeros(len(xy), int)
    X = np.column_stack([xy, np.full(len(xy), z)])
    for p in poses.values():
        Xc = (X - p.C) @ np.asarray(p.R).T
        front = Xc[:, 2] > 0
        uv = np.full((len(X), 2), -1e9)
        uv[front] = cam.project(Xc[front])
        count += front & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
    return count


def test_the_seen_ground_of_the_simulated_flight_matches_projecting_the_ground_into_the_true_cameras(
        sim_flight) -> None:
    """The ground two or more true cameras see (footprints cast from the true poses) is the
    ground that projects inside two or more images, within the border's polygon sampling."""
    poses, cam = sim_flight.poses, sim_flight.camera
    z, valid = heights_of(read_raster(sim_flight.dsm))
    z_ground = float(np.median(z[valid]))
    area = multi_view_area(
        [frame_footprint(p, cam, GroundPlane.horizontal(z_ground)) for p in poses.values()], 2)
    x0, y0, x1, y1 = area.bounds
    step = 0.25
    gx, gy = np.meshgrid(np.arange(x0 - 5, x1 + 5, step), np.arange(y0 - 5, y1 + 5, step))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    brute = (_views_per_point(poses, cam, xy, z_ground) >= 2).sum() * step * step
    print(f"ground seen twice or more: polygons {area.area:.0f} m2, projection {brute:.0f} m2")
    assert area.area == pytest.approx(brute, rel=0.005)
    # 16 frames in two strips with 80 % forward and 60 % side overlap: most of what they see.
    seen = multi_view_area([frame_footprint(p, cam, GroundPlane.horizontal(z_ground)) for p in poses.values()], 1)
    assert 0.75 < area.area / seen.area < 0.98


def test_the_truth_dsm_covers_all_the_seen_ground_and_half_of_it_covers_half(sim_flight) -> None:
    truth = read_raster(sim_flight.dsm)
    full = seen_ground_coverage(sim_flight.poses, sim_flight.camera, truth)
    assert full["frames"] == 16 and full["frames_without_footprint"] == 0
    assert full["fraction"] == pytest.approx(1.0, abs=0.003)
    # Blank the DSM east of the seen ground's middle: the west part is what stays covered.
    z, _ = heights_of(truth)
    plane = GroundPlane.horizontal(full["ground_z"])
    area = multi_view_area([frame_footprint(p, sim_flight.camera, plane) for p in sim_flight.poses.values()])
    xm = 0.5 * (area.bounds[0] + area.bounds[2])
    t = truth.transform
    cols_x = t.c + (np.arange(z.shape[1]) + 0.5) * t.a
    data = np.array(truth.data, dtype=np.float32, copy=True)
    data[..., cols_x > xm] = truth.nodata
    half = seen_ground_coverage(sim_flight.poses, sim_flight.camera,
                                Raster(data, truth.transform, truth.crs, truth.nodata),
                                ground_z=full["ground_z"])
    west = area.intersection(box(area.bounds[0] - 1, area.bounds[1] - 1, xm, area.bounds[3] + 1)).area
    assert half["fraction"] == pytest.approx(west / area.area, abs=0.005)
    assert half["area_m2"] == pytest.approx(full["area_m2"])


def test_a_dsm_grid_smaller_than_the_seen_ground_counts_the_rest_as_uncovered() -> None:
    cam = CameraModel(100, 100, 50.0, 50.0, 49.5, 49.5)
    poses = {0: Pose(NADIR, np.array([0.0, 0.0, 10.0])), 1: Pose(NADIR, np.array([10.0, 0.0, 10.0]))}
    # Footprints 19.8 m square, 10 m apart: 9.8 x 19.8 m seen twice, x from 0.1 to 9.9.
    # A grid over x 0..5, y -10..10 (10 x 40 cells of 0.5 m, every centre inside the area): the
    # rest of the area, x 5 to 9.9, lies outside it and counts as uncovered.
    dsm = Raster(np.zeros((1, 40, 10), np.float32), Affine(0.5, 0, 0.0, 0, -0.5, 10.0), None, -9999.0)
    c = seen_ground_coverage(poses, cam, dsm, ground_z=0.0)
    assert c["area_m2"] == pytest.approx(9.8 * 19.8)
    assert c["covered_m2"] == pytest.approx(10 * 40 * 0.25)
    assert c["fraction"] == pytest.approx(100.0 / (9.8 * 19.8))
    dsm.data[0, :, :4] = -9999.0  # nodata cells are not covered
    assert seen_ground_coverage(poses, cam, dsm, ground_z=0.0)["covered_m2"] == pytest.approx(6 * 40 * 0.25)


# --------------------------------------------------------------------------
# The greedy cover of the depth frames
# --------------------------------------------------------------------------
def _strip(spacing: float, Q: np.ndarray | None = None, first: int = 0):
    """Five nadir frames along x, ``spacing`` m apart, 10 m above tie-points at z = 0 (a
    footprint of 9.9 x 7.9 m), window [1, 2, 3] (+ ``first``), members 0 and 4 posed by PnP;
    ``Q`` rotates the whole scene (a model frame that is not z-up)."""
    Q = np.eye(3) if Q is None else Q
    cam = CameraModel(100, 80, 100.0, 100.0, 49.5, 39.5)
    ids = [first + k for k in range(5)]
    poses = {f: Pose(NADIR @ Q.T, Q @ np.array([k * spacing, 0.0, 10.0])) for k, f in enumerate(ids)}
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 4 * spacing, 200), rng.uniform(-3, 3, 200), np.zeros(200)]) @ Q.T
    cluster = Cluster(id=first, frames=ids, window=ids[1:4], middle=ids[2])
    result = WindowResult(cluster=first, poses={f: poses[f] for f in ids[1:4]}, stats=BAStats("t", True),
                          points=pts, camera=cam, localized={ids[0]: poses[ids[0]], ids[4]: poses[ids[4]]})
    return cluster, result


def _middle_then_set(frames: list[int]) -> tuple[int, set[int]]:
    """The first frame and the others as a set (frames that add as much are taken in either order)."""
    assert len(set(frames)) == len(frames)
    return frames[0], set(frames[1:])


def test_cover_adds_the_window_frames_that_see_new_ground_then_nothing_already_covered() -> None:
    # 60 % overlap: each window neighbour adds 4 of its 9.9 m (40 %) beyond the middle's map;
    # the members at the ends see nothing new that a second frame sees.
    cluster, result = _strip(4.0)
    assert _middle_then_set(depth_frames(cluster, result, "cover")) == (2, {1, 3})
    assert depth_frames(cluster, result, "middle") == [2]
    # 95 % overlap: a neighbour adds 5 % of a footprint, less than cover_gain (10 %).
    cluster, result = _strip(0.495)
    assert depth_frames(cluster, result, "cover") == [2]
    assert _middle_then_set(DepthCover(min_gain=0.03).choose(cluster, result)) == (2, {1, 3})


def test_cover_remembers_the_ground_earlier_clusters_mapped() -> None:
    cover = DepthCover()
    assert _middle_then_set(cover.choose(*_strip(4.0))) == (2, {1, 3})
    # The three maps cover x from -0.95 to 16.95 (all the ground two frames see), 7.9 m wide.
    assert cover.covered.area == pytest.approx((2 * 4.0 + 9.9) * 7.9, rel=1e-6)
    # A second pass over the same ground (frames 10-14): all of it is mapped already.
    assert cover.choose(*_strip(4.0, first=10)) == [12]


def test_cover_works_in_a_model_frame_that_is_not_z_up() -> None:
    from scipy.spatial.transform import Rotation

    Q = Rotation.from_euler("xyz", [70.0, 20.0, -35.0], degrees=True).as_matrix()
    cover = DepthCover()
    assert _middle_then_set(cover.choose(*_strip(4.0, Q))) == (2, {1, 3})
    assert cover.normal == pytest.approx(Q @ np.array([0.0, 0.0, 1.0]))


def test_cover_of_a_fallback_window_or_one_without_tie_points_is_its_middle() -> None:
    cluster, result = _strip(4.0)
    result.fallback = True
    assert depth_frames(cluster, result, "cover") == [2]
    cluster, result = _strip(4.0)
    result.points = np.zeros((0, 3))
    assert depth_frames(cluster, result, "cover") == [2]


def test_cover_maps_the_ground_of_a_frame_it_may_not_use_from_the_others() -> None:
    # The middle frame is oblique (say): not mapped, so both neighbours map the strip's middle.
    cluster, result = _strip(4.0)
    out = depth_frames(cluster, result, "cover", usable=lambda f: f != 2)
    assert 2 not in out and {1, 3} <= set(out)
    assert depth_frames(cluster, result, "cover", usable=lambda f: False) == []
