"""A simulated flight end to end: files read back by the ingestion, truth against geometry,
feature matching between consecutive frames, determinism and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from zedmap_gis.cli import main
from zedmap_gis.frames import read_camera_file, read_frame, read_gnss_csv
from zedmap_gis.frames.intrinsics import camera_from_exif
from zedmap_gis.geometry import rotation_from_ypr, ypr_from_rotation
from zedmap_gis.georef.crs import GeoConverter, resolve_crs
from zedmap_gis.io import read_raster
from zedmap_gis.simulate import SimParams, simulate
from zedmap_gis.simulate import materials as M  # noqa: N812

PARAMS = SimParams(
    frames=8,
    strips=2,
    width=640,
    height=480,
    seed=5,
    marker_size_m=(1.2, 1.6),
    gnss_bias_m=(1.0, -2.0, 0.5),
    exposure_sigma_ev=0.15,
    motion_blur_px=1.2,
)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("sim")
    return simulate(out, PARAMS, keep_scene=True)


@pytest.fixture(scope="module")
def doc(flight) -> dict:
    return json.loads(flight.poses_json.read_text())


def test_layout_and_result(flight) -> None:
    out = flight.out_dir
    assert sorted(p.name for p in (out / "images").iterdir()) == flight.frame_names
    assert flight.frame_names[0] == "SIM_0001.JPG" and len(flight.images) == 8
    for p in (out / "gnss.csv", out / "camera.json", out / "gcp_list.txt",
              out / "truth" / "poses.json", out / "truth" / "dsm.tif", out / "truth" / "ortho.tif",
              out / "truth" / "markers.csv"):
        assert p.is_file(), p
    assert sorted(flight.depth) == flight.frame_names
    assert flight.crs == "EPSG:32633"
    assert flight.cell < flight.gsd  # truth finer than the frames
    assert 0.12 < flight.gsd < 0.15  # 60 m, 24 mm equivalent, 640 px


def test_exif_and_xmp_round_trip(flight, doc) -> None:
    conv = GeoConverter(resolve_crs("EPSG:32633"))
    takeoff_z = flight.takeoff[2]
    cam = flight.camera
    for f in doc["frames"]:
        fr = read_frame(flight.images_dir / f["name"])
        assert fr.warnings == []
        assert (fr.width, fr.height) == (640, 480)
        assert (fr.make, fr.model) == ("ZEDMAP", "SIMULATOR")
        assert fr.capture_time.isoformat() == f["time"]
        # GNSS: the noisy fix, to a millimetre
        xyz = conv.to_projected(fr.gnss.lat, fr.gnss.lon, fr.gnss.altitude)[0]
        assert np.abs(xyz - np.array(f["gnss"])).max() < 2e-3
        # ... which is the truth plus noise plus the bias
        err = xyz - np.array(f["C"])
        assert np.abs(err[:2] - np.array([1.0, -2.0])).max() < 4 * 2.0 + 1e-6
        # XMP: true height above the take-off ground, gimbal = attitude + IMU noise
        assert fr.relative_altitude == pytest.approx(f["C"][2] - takeoff_z, abs=0.006)
        assert fr.relative_altitude == pytest.approx(60.0, abs=1.5)
        g = fr.gimbal
        assert (g.yaw, g.pitch, g.roll) == pytest.approx(tuple(f["gimbal"]), abs=0.006)
        dyaw = (g.yaw - f["yaw"] + 180) % 360 - 180
        assert abs(dyaw) < 1.0 and abs(g.pitch - f["pitch"]) < 1.0 and abs(g.roll - f["roll"]) < 1.0
        assert fr.flight is not None
        # EXIF-guessed intrinsics equal the true ones (sensor table, then 35 mm)
        guess = camera_from_exif(fr)
        assert "sensor-table" in guess.source
        assert guess.fx == pytest.approx(cam.fx, abs=1e-3)
        assert fr.focal_35mm == 24.0
        assert fr.focal_35mm / 43.2666 * math.hypot(640, 480) == pytest.approx(cam.fx, rel=2e-3)


def test_gnss_csv_and_camera_file(flight, doc) -> None:
    fixes = read_gnss_csv(flight.gnss_csv)
    assert list(fixes) == flight.frame_names
    conv = GeoConverter(resolve_crs("EPSG:32633"))
    for f in doc["frames"]:
        fix = fixes[f["name"]]
        xyz = conv.to_projected(fix.lat, fix.lon, fix.altitude)[0]
        assert np.abs(xyz - np.array(f["gnss"])).max() < 2e-3
        assert fix.yaw == pytest.approx(f["gimbal"][0], abs=1e-3)
    cam = read_camera_file(flight.camera_json)
    truth = flight.camera
    for k in ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"):
        assert getattr(cam, k) == pytest.approx(getattr(truth, k), abs=1e-9), k
    assert (truth.k1, truth.k2) == (-0.015, 0.004)
    assert doc["camera"]["fx"] == pytest.approx(truth.fx)


def test_poses_follow_the_conventions(flight, doc) -> None:
    yaws = []
    for f in doc["frames"]:
        R = np.array(f["R"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.allclose(R, rotation_from_ypr(f["yaw"], f["pitch"], f["roll"]), atol=1e-12)
        # pitch is jittered around -90 and may pass it (tilt beyond nadir): the angles are
        # those of rotation_from_ypr, which is continuous there
        assert abs(f["pitch"] + 90) < 3.5 and abs(f["roll"]) < 3.5
        assert np.allclose(rotation_from_ypr(*ypr_from_rotation(R)), R, atol=1e-9)
        assert np.allclose(flight.poses[f["name"]].R, R) and np.allclose(flight.poses[f["name"]].C, f["C"])
        assert R[2] @ np.array([0, 0, -1.0]) > 0.99  # looking down
        yaws.append(f["yaw"])
    # serpentine: the second strip flies (and looks) back
    d = (yaws[4] - yaws[0] + 180) % 360 - 180
    assert abs(abs(d) - 180) < 6
    times = [f["time"] for f in doc["frames"]]
    assert times == sorted(times)
    # forward spacing from the overlap: (1 - 0.8) x 480 px x GSD
    C = np.array([f["C"] for f in doc["frames"]])
    step = np.linalg.norm(np.diff(C[:4, :2], axis=0), axis=1)
    assert np.allclose(step, 0.2 * 480 * flight.gsd, atol=2.0)


def test_truth_rasters_are_valid_cogs_of_the_scene(flight) -> None:
    from rio_cogeo.cogeo import cog_validate

    for path in (flight.dsm, flight.ortho):
        valid, errors, _warnings = cog_validate(str(path))
        assert valid, errors
    scene = flight.scene
    dsm = read_raster(flight.dsm)
    assert dsm.crs == "EPSG:32633" and dsm.data.dtype == np.float32
    assert np.array_equal(dsm.data[0], scene.heights)
    assert tuple(dsm.transform)[:6] == tuple(scene.grid.transform)[:6]
    ortho = read_raster(flight.ortho)
    assert ortho.data.shape == (3, scene.grid.rows, scene.grid.cols)
    assert np.array_equal(np.moveaxis(ortho.data, 0, 2), scene.albedo)
    # plausible elevations: terrain around 350 m, buildings up to 25 m above
    assert dsm.data.min() > 340 and dsm.data.max() < 385


def test_dsm_under_a_building_is_the_roof_height(flight) -> None:
    scene = flight.scene
    dsm = read_raster(flight.dsm).data[0]
    g = scene.grid
    kinds = {b.kind for b in scene.buildings}
    assert {"building"} <= kinds
    roofs = {"flat": 0, "gabled": 0}
    for b in scene.buildings:
        if b.kind != "building":
            continue
        r0, r1, c0, c1 = g.window(b.cx - 30, b.cy - 30, b.cx + 30, b.cy + 30)
        xs, ys = np.meshgrid(g.xs(c0, c1), g.ys(r0, r1))
        roof_cells = np.isin(scene.material[r0:r1, c0:c1], M.BUILDING_MATERIALS)
        mine = (scene.obj[r0:r1, c0:c1] == b.id) & roof_cells  # (paving around has its id too)
        assert mine.sum() > 100
        expect = b.roof_height(xs[mine], ys[mine])
        assert np.abs(dsm[r0:r1, c0:c1][mine] - expect).max() < 1e-3
        assert np.all(expect >= b.base_z + b.eave - 1e-6) and np.all(expect <= b.top_z + 1e-6)
        assert 2.9 <= b.ridge <= 25.0
        roofs[b.roof] += 1
    assert roofs["flat"] >= 1 and roofs["gabled"] >= 1
    # the low-texture roof and the pond are there
    assert (scene.material == M.ROOF_UNIFORM).any() and (scene.material == M.WATER).any()


def test_depth_maps_are_z_depths_of_the_surface(flight, doc) -> None:
    scene = flight.scene
    cam = flight.camera
    g = scene.grid
    rng = np.random.default_rng(0)
    for f in doc["frames"][:3]:
        depth = np.load(flight.depth[f["name"]])
        assert depth.shape == (480, 640) and depth.dtype == np.float32
        assert np.isfinite(depth).mean() > 0.999
        R, C = np.array(f["R"]), np.array(f["C"])
        uv = np.column_stack([rng.uniform(0, 639, 3000), rng.uniform(0, 479, 3000)])
        iu, iv = np.round(uv).astype(int).T
        uv = np.column_stack([iu, iv]).astype(float)
        X = (cam.pixel_rays(uv) * depth[iv, iu, None]) @ R + C
        r, c = g.cell_of(X[:, 0], X[:, 1])
        top = scene.heights[r, c]
        # no point is above the surface (a wall point lies on the edge of two columns: the
        # highest of the neighbours); most lie on a column top (walls are the rest)
        pad = np.pad(scene.heights, 1, mode="edge")
        near = np.max([pad[r + 1 + dr, c + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], 0)
        assert np.all(X[:, 2] <= near + 2e-3)
        assert np.mean(np.abs(X[:, 2] - top) < 2e-3) > 0.85


def test_gcp_list_matches_the_projected_markers(flight, doc) -> None:
    from zedmap_gis.metrics.markers import parse_gcp_list

    gcp = parse_gcp_list(flight.gcp_list)
    assert flight.gcp_list.read_text().splitlines()[0] == "EPSG:32633"
    markers = {m.id: m for m in flight.markers}
    assert len(markers) == PARAMS.markers
    assert {m.surface for m in flight.markers} == {"ground", "roof"}
    zs = [m.z for m in flight.markers]
    assert max(zs) - min(zs) > 2.5  # roof markers give vertical separations
    assert len(gcp.observations) == len(flight.observations) > 2 * len(markers)
    cam = flight.camera
    frames = {f["name"]: f for f in doc["frames"]}
    seen: dict[str, int] = {}
    for obs in gcp.observations:
        m = markers[obs.name]
        assert np.allclose(gcp.markers[obs.name], [m.x, m.y, m.z], atol=1e-4)
        f = frames[obs.image]
        Xc = (np.array([m.x, m.y, m.z]) - np.array(f["C"])) @ np.array(f["R"]).T
        assert np.abs(cam.project(Xc[None])[0] - obs.uv).max() < 2e-3
        seen[obs.name] = seen.get(obs.name, 0) + 1
    assert sum(1 for n in seen.values() if n >= 2) >= len(markers) // 2
    # markers.csv lists them all
    lines = (flight.truth_dir / "markers.csv").read_text().splitlines()
    assert lines[0].startswith("id,x,y,z") and len(lines) == len(markers) + 1


def test_marker_centres_appear_at_their_gcp_pixels(flight) -> None:
    """The checker corner of every sighted marker is found in the JPEG at the listed pixel."""
    errors = []
    by_image: dict[str, list] = {}
    for mid, name, u, v in flight.observations:
        by_image.setdefault(name, []).append((mid, u, v))
    for name, obs in by_image.items():
        gray = cv2.cvtColor(cv2.imread(str(flight.images_dir / name)), cv2.COLOR_BGR2GRAY)
        for _mid, u, v in obs:
            if not (6 < u < 633 and 6 < v < 473):
                continue
            pt = np.array([[[u, v]]], dtype=np.float32)
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.001)
            ref = cv2.cornerSubPix(gray.astype(np.float32), pt.copy(), (2, 2), (-1, -1), crit)
            errors.append(float(np.linalg.norm(ref[0, 0] - pt[0, 0])))
    errors = np.array(errors)
    assert len(errors) >= 10
    assert np.median(errors) < 0.3 and np.percentile(errors, 90) < 0.8, errors


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _quadrant_inliers(flight, detector: str, i: int, j: int) -> tuple[np.ndarray, float]:
    """RANSAC inliers of an essential matrix (true K, undistorted points) per quadrant of
    frame i, and their median Sampson error (pixels) under the *true* relative pose."""
    cam = flight.camera
    K, dist = cam.K, cam.dist
    a = cv2.imread(str(flight.images[i]), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(flight.images[j]), cv2.IMREAD_GRAYSCALE)
    if detector == "orb":
        det = cv2.ORB_create(20000)
        norm = cv2.NORM_HAMMING
    else:
        det = cv2.SIFT_create()
        norm = cv2.NORM_L2

    def spread(img: np.ndarray) -> tuple[list, np.ndarray]:
        """The 1000 strongest keypoints of each quadrant (as a grid-spreading matcher does)."""
        h2, w2 = img.shape[0] / 2, img.shape[1] / 2
        cells: dict[int, list] = {0: [], 1: [], 2: [], 3: []}
        for k in det.detect(img, None):
            cells[int(k.pt[0] >= w2) + 2 * int(k.pt[1] >= h2)].append(k)
        kps = [k for c in cells.values() for k in sorted(c, key=lambda k: -k.response)[:1000]]
        return det.compute(img, kps)

    ka, da = spread(a)
    kb, db = spread(b)
    matches = cv2.BFMatcher(norm).knnMatch(da, db, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    pa = np.float32([ka[m.queryIdx].pt for m in good])
    pb = np.float32([kb[m.trainIdx].pt for m in good])
    ua = cv2.undistortPoints(pa.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    ub = cv2.undistortPoints(pb.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    _E, mask = cv2.findEssentialMat(ua, ub, K, cv2.RANSAC, 0.999, 1.0)
    inl = mask.ravel().astype(bool)
    # the true essential matrix: x_b ~ R_ab x_a + t_ab
    pa_, pb_ = flight.poses[flight.frame_names[i]], flight.poses[flight.frame_names[j]]
    Rab = pb_.R @ pa_.R.T
    tab = pb_.R @ (pa_.C - pb_.C)
    E = _skew(tab) @ Rab
    Ki = np.linalg.inv(K)
    xa = np.column_stack([ua[inl], np.ones(inl.sum())]) @ Ki.T
    xb = np.column_stack([ub[inl], np.ones(inl.sum())]) @ Ki.T
    Ex, Etx = xa @ E.T, xb @ E
    sampson = np.abs(np.sum(xb * Ex, 1)) / np.sqrt(
        Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
    ) * cam.fx
    w, h = cam.width / 2, cam.height / 2
    q = (pa[inl, 0] >= w).astype(int) + 2 * (pa[inl, 1] >= h).astype(int)
    return np.bincount(q, minlength=4), float(np.median(sampson))


@pytest.mark.parametrize("detector", ["orb", "sift"])
def test_features_match_in_every_quadrant(flight, detector: str) -> None:
    """Consecutive frames of both strips: many RANSAC inliers in every quadrant, and they
    obey the true epipolar geometry (sub-pixel Sampson error)."""
    for i, j in ((0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (6, 7)):
        counts, err = _quadrant_inliers(flight, detector, i, j)
        assert counts.min() >= 15 and counts.sum() >= 250, (detector, i, j, counts)
        assert err < (0.5 if detector == "orb" else 0.2), (detector, i, j, err)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_same_seed_same_files(tmp_path: Path) -> None:
    small = SimParams(frames=3, strips=1, width=320, height=240, seed=11, markers=4,
                      exposure_sigma_ev=0.2, motion_blur_px=2.0)
    simulate(tmp_path / "a", small)
    simulate(tmp_path / "b", small)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) > 10
    for k in a:
        assert a[k] == b[k], k
    other = SimParams(**{**small.to_dict(), "seed": 12})
    simulate(tmp_path / "c", other)
    c = _files(tmp_path / "c")
    assert c["images/SIM_0001.JPG"] != a["images/SIM_0001.JPG"]


def test_cli_no_gnss(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "nognss"
    rc = main(["simulate", str(out), "--frames", "3", "--strips", "1", "--width", "320",
               "--height", "240", "--no-gnss", "--seed", "2", "--markers", "4", "--json",
               "--progress", "none"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 3 and summary["gnss_csv"] is None
    assert not (out / "gnss.csv").exists()
    doc = json.loads((out / "truth" / "poses.json").read_text())
    assert all(f["gnss"] is None for f in doc["frames"])
    for p in sorted((out / "images").glob("*.JPG")):
        fr = read_frame(p)
        assert fr.gnss is None and fr.relative_altitude == pytest.approx(60.0, abs=1.5)
        assert fr.gimbal is not None and fr.focal_mm is not None
    # a second run with GNSS and fewer frames leaves no stale files behind
    rc = main(["simulate", str(out), "--frames", "2", "--strips", "1", "--width", "320",
               "--height", "240", "--seed", "2", "--markers", "4", "--no-depth", "-q"])
    assert rc == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == ["SIM_0001.JPG", "SIM_0002.JPG"]
    assert not list((out / "truth" / "depth").glob("*.npy"))
    assert read_frame(out / "images" / "SIM_0001.JPG").gnss is not None


@pytest.mark.parametrize(
    "args",
    [
        ["--frames", "0"],
        ["--frames", "three"],
        ["--strips", "5", "--frames", "3"],
        ["--gnss-sigma", "2"],
        ["--gnss-sigma", "a,b"],
        ["--altitude", "-5"],
        ["--forward-overlap", "1.2"],
        ["--width", "10"],
        ["--crs", "EPSG:4326"],
        ["--crs", "nonsense"],
        ["--jitter", "1,2"],
        ["--distortion", "0.1", "--no-distortion"],
        ["--building-height", "5,40", "--altitude", "30"],
        ["--start-time", "yesterday"],
    ],
)
def test_cli_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], args) -> None:
    rc = main(["simulate", str(tmp_path / "x"), *args])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("zedmap: error: simulate:"), err
    assert not (tmp_path / "x" / "images").exists()
