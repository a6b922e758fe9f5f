"""The simulator's fixed-wing mode: banked turns, the camera fixed to the airframe, the
compact camera's EXIF, and the truth of tilted frames against independent geometry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import Polygon

from zedmap_gis.cli import main
from zedmap_gis.errors import ZedmapError
from zedmap_gis.frames import read_camera_file, read_frame, read_gnss_csv
from zedmap_gis.geometry import rotation_from_ypr
from zedmap_gis.simulate import SimParams, cast_rays, make_camera, simulate
from zedmap_gis.simulate.fixedwing import (
    G,
    airframe_rotation,
    make_track,
    plan_fixed_wing,
    spacings,
    turn_radius,
)
from zedmap_gis.simulate.flight import border_rays, wrap180
from zedmap_gis.simulate.render import FAR, SIDE, TOP
from zedmap_gis.simulate.write import COMPACT_MODEL, COMPACT_SENSOR_WIDTH_MM

#: Level flight, no jitter: the plan's geometry is exact.
EXACT = {"attitude_jitter_deg": (0.0, 0.0, 0.0), "position_jitter_m": (0.0, 0.0), "body_pitch_deg": 0.0}


def plan(**kw):
    p = SimParams.fixed_wing(**kw).validate()
    return p, plan_fixed_wing(p, make_camera(p), (1000.0, 2000.0), np.random.default_rng(0))


def footprint(f, camera) -> Polygon:
    """Footprint on flat ground at the take-off (``C[2]`` is the height above it)."""
    rays = border_rays(camera, 8) @ f.R
    pts = f.C[None, :2] + ((0.0 - f.C[2]) / rays[:, 2])[:, None] * rays[:, :2]
    top, bottom, left, right = np.split(pts, 4)
    return Polygon(np.concatenate([top, right, bottom[::-1], left[::-1]])).convex_hull


def circle_radius(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Radius of the circle through three points (2D)."""
    ab, bc, ca = np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c)
    cross = abs((b - a)[0] * (c - a)[1] - (b - a)[1] * (c - a)[0])
    return ab * bc * ca / (2.0 * cross)


# --------------------------------------------------------------------------
# The plan (no rendering)
# --------------------------------------------------------------------------
def test_camera_attitude_is_the_airframes() -> None:
    # level flight: a nadir camera, image top towards the nose, as rotation_from_ypr says
    for heading in (0.0, 37.0, 200.0):
        assert np.allclose(airframe_rotation(heading, 0.0, 0.0), rotation_from_ypr(heading, -90.0, 0.0))
    R = airframe_rotation(30.0, 0.0, 25.0)
    axis = R[2]  # optical axis in the world
    assert math.degrees(math.acos(-axis[2])) == pytest.approx(25.0)
    # right wing down: the belly (and the camera) looks out to the left of the heading
    left = np.array([-math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    assert axis @ left > 0.4
    assert R[0][2] == pytest.approx(-math.sin(math.radians(25.0)))  # image x axis dips right
    # nose up: the camera looks forward of nadir
    fwd = np.array([math.sin(math.radians(30.0)), math.cos(math.radians(30.0)), 0.0])
    assert airframe_rotation(30.0, 4.0, 0.0)[2] @ fwd == pytest.approx(math.sin(math.radians(4.0)))


@pytest.mark.parametrize("side_overlap", [0.3, 0.85])  # quarter circles and a straight; a bulb
def test_strips_turns_and_bank(side_overlap: float) -> None:
    p, frames = plan(frames=30, strips=3, heading_deg=30.0, side_overlap=side_overlap,
                     width=800, height=600, **EXACT)
    cam = make_camera(p)
    da, dc = spacings(p)
    r = turn_radius(p)
    assert (dc >= 2 * r) == (side_overlap == 0.3)
    phases = [f.phase for f in frames]
    assert phases[0] == "strip" and phases[-1] == "strip" and "turn" in phases
    assert [f.strip for f in frames] == sorted(f.strip for f in frames) and frames[-1].strip == 2
    # frames every forward spacing along the track: consecutive centres da apart on the strips
    C = np.array([f.C for f in frames])
    steps = np.linalg.norm(np.diff(C[:, :2], axis=0), axis=1)
    level = [i for i in range(len(frames) - 1) if frames[i].phase == frames[i + 1].phase == "strip"
             and frames[i].strip == frames[i + 1].strip]
    assert np.allclose(steps[level], da, atol=1e-6)
    assert np.all(steps <= da + 1e-6)  # chords of the arcs are shorter
    times = [(f.time - frames[0].time).total_seconds() for f in frames]
    assert np.allclose(np.diff(times), da / p.speed_mps, atol=1e-5)
    # strips are straight, parallel, dc apart (to the right), flown both ways along the heading
    right = np.array([math.cos(math.radians(30)), -math.sin(math.radians(30))])
    for s in range(3):
        on = [f for f in frames if f.strip == s and f.phase == "strip"]
        offs = [(f.C[:2] - np.array([1000.0, 2000.0])) @ right for f in on]
        assert np.allclose(offs, (s - 1) * dc, atol=1e-6)
        assert all(abs(wrap180(f.body[0] - (30.0 if s % 2 == 0 else 210.0))) < 1e-9 for f in on)
        assert all(f.C[2] == p.altitude_m for f in on)
    # overlaps of level frames on flat ground: forward 0.6; sideways 0.3 less the strips'
    # along-track stagger (the turns do not end on a frame)
    fp = {f.index: footprint(f, cam) for f in frames}
    a, b = frames[1], frames[2]
    assert fp[a.index].intersection(fp[b.index]).area / fp[a.index].area == pytest.approx(0.6, abs=0.02)
    fwd = np.array([math.sin(math.radians(30)), math.cos(math.radians(30))])
    along = p.altitude_m * cam.height / cam.fy
    s0 = min((f for f in frames if f.strip == 0 and f.phase == "strip"),
             key=lambda f: abs((f.C[:2] - (1000.0, 2000.0)) @ fwd))
    s1 = min((f for f in frames if f.strip == 1 and f.phase == "strip"),
             key=lambda f: np.linalg.norm(f.C[:2] - s0.C[:2]))
    stagger = abs((s1.C[:2] - s0.C[:2]) @ fwd)
    side = fp[s0.index].intersection(fp[s1.index]).area / fp[s0.index].area
    assert side == pytest.approx(side_overlap * (1 - stagger / along), abs=0.03)
    # the roll: level on the strips away from the turns, the coordinated bank in the turns
    track = make_track(p, (1000.0, 2000.0))
    window = p.speed_mps * p.bank_deg / 60.0
    for f in frames:
        seg = track.segment(f.index * da)
        far_from_turns = seg.phase == "strip" and (
            f.index * da - seg.s0 > window / 2 or seg.s0 == 0.0) and (
            seg.s0 + seg.length - f.index * da > window / 2 or f is frames[-1])
        if far_from_turns:
            assert f.body[2] == 0.0
    s = np.linspace(0.0, track.length, 20001)
    roll = np.array([track.roll(x, window) for x in s])
    assert np.abs(roll).max() == pytest.approx(p.bank_deg, abs=1e-9)
    assert np.abs(roll).max() <= p.bank_deg + 1e-9
    turns = [f for f in frames if f.phase == "turn"]
    assert max(abs(f.body[2]) for f in turns) > 0.6 * p.bank_deg
    # independent check of the bank: the radius of the track where the roll is full
    full = np.flatnonzero(np.abs(np.abs(roll) - p.bank_deg) < 1e-9)
    k = full[len(full) // 2]
    pts = [track.at(s[k + d])[0] for d in (-40, 0, 40)]
    radius = circle_radius(*pts)
    assert math.degrees(math.atan(p.speed_mps**2 / (G * radius))) == pytest.approx(p.bank_deg, abs=1e-6)
    # the camera tilts with the roll: off nadir by the roll in level-pitch flight
    for f in frames:
        tilt = math.degrees(math.acos(-f.R[2][2]))
        assert tilt == pytest.approx(abs(f.body[2]), abs=1e-6)
        assert np.allclose(f.R, rotation_from_ypr(f.yaw, f.pitch, f.roll), atol=1e-9)


def test_bank_angle_is_configurable() -> None:
    for bank in (20.0, 40.0):
        p, frames = plan(frames=30, strips=2, bank_deg=bank, speed_mps=15.0, **EXACT)
        track = make_track(p, (0.0, 0.0))
        s = np.linspace(0.0, track.length, 5001)
        roll = [abs(track.roll(x, p.speed_mps * bank / 60.0)) for x in s]
        assert max(roll) == pytest.approx(bank, abs=1e-9)
        assert max(abs(f.body[2]) for f in frames) <= bank + 1e-9
        assert turn_radius(p) == pytest.approx(15.0**2 / (G * math.tan(math.radians(bank))))


def test_jitter_and_reports() -> None:
    p, frames = plan(frames=30, strips=3)
    body = np.array([f.body for f in frames if f.phase == "strip"])
    assert 0.5 < np.std(body[:, 2]) < 6.0  # roll jitter of 3 degrees on the strips
    assert np.mean(body[:, 1]) == pytest.approx(3.0, abs=1.5)  # nose up a few degrees
    from zedmap_gis.simulate.flight import finalize_flight

    finalize_flight(frames, 300.0, p, np.random.default_rng(1))
    for f in frames:
        assert f.C[2] == pytest.approx(300.0 + f.relative_altitude)
        assert abs(wrap180(f.flight[0] - f.body[0])) < 1.5 and abs(f.flight[2] - f.body[2]) < 1.5


@pytest.mark.parametrize(
    "kw",
    [
        {"frames": 6, "strips": 3},
        {"platform": "helicopter"},
        {"exif_style": "phone"},
        {"bank_deg": 75.0},
        {"speed_mps": 1.0},
        {"relief_m": 300.0},
        {"relief_m": 75.0},  # 80 m altitude: less than 10 m over the relief
        {"relief_slope": 1.5},
        {"view_limit_deg": 85.0},
    ],
)
def test_invalid_fixed_wing_parameters(kw) -> None:
    with pytest.raises(ZedmapError) as err:
        SimParams.fixed_wing(**kw).validate()
    assert "\n" not in str(err.value) and str(err.value).startswith("simulate:")


# --------------------------------------------------------------------------
# A rendered fixed-wing flight
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("fixed_wing")
    # strips close enough for bulb turns: their long arc at full bank holds frames
    params = SimParams.fixed_wing(frames=14, strips=2, width=640, height=480, seed=4, relief_m=20.0,
                                  markers=8, side_overlap=0.75)
    return simulate(out, params, keep_scene=True)


def test_tilted_depth_is_the_ray_cast_truth(flight) -> None:
    """Every pixel of every frame hits something; the depth of banked frames is the z-depth of
    the first surface along the pixel's ray (cast independently of the renderer's pixel loop),
    on the scene's columns inside the grid and on the continued ground beyond it."""
    scene, cam = flight.scene, flight.camera
    g = scene.grid
    doc = json.loads(flight.poses_json.read_text())
    banked = [f for f in doc["frames"] if abs(f["body"][2]) > 20.0]
    assert banked and all(f["phase"] == "turn" for f in banked)
    rng = np.random.default_rng(3)
    far_seen = 0
    for f in banked + doc["frames"][:1]:
        depth = np.load(flight.depth[f["name"]])
        assert np.isfinite(depth).all()
        R, C = np.array(f["R"]), np.array(f["C"])
        iu = rng.integers(0, cam.width, 4000)
        iv = rng.integers(0, cam.height, 4000)
        rays = cam.pixel_rays(np.column_stack([iu, iv]).astype(float)) @ R  # world, z-depth 1
        t, kind, X = cast_rays(scene, np.repeat(C[None], len(rays), 0), rays)
        assert np.allclose(depth[iv, iu], t, rtol=1e-6, atol=1e-3)
        inside = kind != FAR
        r, c = g.cell_of(X[inside, 0], X[inside, 1])
        pad = np.pad(scene.heights, 1, mode="edge")
        near = np.max([pad[r + 1 + dr, c + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], 0)
        assert np.all(X[inside, 2] <= near + 2e-3)  # never above the surface
        top = kind[inside] == TOP  # a column top, at its height; else a wall (SIDE)
        assert np.abs(X[inside, 2][top] - scene.heights[r, c][top]).max() < 2e-3
        assert top.mean() > 0.5 and np.all(kind[inside] <= SIDE) and np.all(kind[inside] > 0)
        # beyond the grid: on the bare ground's function, outside the grid's box (or on its
        # edge, where the ray leaves the grid below the continued ground: a cut face)
        far = ~inside
        far_seen += int(far.sum())
        if far.any():
            gap = X[far, 2] - scene.terrain.height(X[far, 0], X[far, 1])
            x0, y0, x1, y1 = g.bounds
            xf, yf = X[far, 0], X[far, 1]
            assert np.all((xf <= x0 + 1e-6) | (xf >= x1 - 1e-6) | (yf <= y0 + 1e-6) | (yf >= y1 - 1e-6))
            assert np.all(gap < 2e-3) and np.mean(np.abs(gap) < 2e-3) > 0.95
            edge = np.minimum.reduce([np.abs(xf - x0), np.abs(xf - x1), np.abs(yf - y0), np.abs(yf - y1)])
            assert np.all(edge[gap < -2e-3] < 1e-6)
    assert far_seen > 0  # the banked frames look beyond the detailed scene


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def test_banked_frames_obey_the_true_epipolar_geometry(flight) -> None:
    """SIFT matches between consecutive frames, banked ones included, fit the true relative
    pose to a fraction of a pixel: the pixels and the tilted truth agree."""
    import cv2

    cam = flight.camera
    K, dist = cam.K, cam.dist
    sift = cv2.SIFT_create(4000)
    frames = flight.frames
    checked_banked = 0
    for i in range(len(frames) - 1):
        a, b = frames[i], frames[i + 1]
        ia = cv2.imread(str(flight.images[i]), cv2.IMREAD_GRAYSCALE)
        ib = cv2.imread(str(flight.images[i + 1]), cv2.IMREAD_GRAYSCALE)
        ka, da = sift.detectAndCompute(ia, None)
        kb, db = sift.detectAndCompute(ib, None)
        good = [m[0] for m in cv2.BFMatcher().knnMatch(da, db, k=2)
                if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
        if len(good) < 60:
            continue
        pa = np.float32([ka[m.queryIdx].pt for m in good]).reshape(-1, 1, 2)
        pb = np.float32([kb[m.trainIdx].pt for m in good]).reshape(-1, 1, 2)
        xa = cv2.undistortPoints(pa, K, dist).reshape(-1, 2)
        xb = cv2.undistortPoints(pb, K, dist).reshape(-1, 2)
        _F, mask = cv2.findFundamentalMat(xa, xb, cv2.FM_RANSAC, 1.0 / cam.fx, 0.999)
        inl = mask.ravel().astype(bool)
        assert inl.sum() >= 30, (a.name, b.name, inl.sum())
        Rab = b.R @ a.R.T
        tab = b.R @ (a.C - b.C)
        E = _skew(tab) @ Rab
        ha = np.column_stack([xa[inl], np.ones(inl.sum())])
        hb = np.column_stack([xb[inl], np.ones(inl.sum())])
        Ex, Etx = ha @ E.T, hb @ E
        sampson = np.abs(np.sum(hb * Ex, 1)) / np.sqrt(
            Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2) * cam.fx
        assert np.median(sampson) < 0.3, (a.name, b.name, np.median(sampson))
        checked_banked += int(max(abs(a.body[2]), abs(b.body[2])) > 20.0)
    assert checked_banked >= 1


def test_compact_camera_exif_reads_back(flight) -> None:
    cam = flight.camera
    doc = json.loads(flight.poses_json.read_text())
    for f in doc["frames"]:
        path = flight.images_dir / f["name"]
        fr = read_frame(path)
        assert fr.warnings == []
        assert (fr.make, fr.model) == ("Canon", COMPACT_MODEL)
        assert fr.focal_mm == pytest.approx(cam.fx * COMPACT_SENSOR_WIDTH_MM / 640, abs=1e-6)
        assert fr.focal_35mm is None  # no 35 mm value
        assert fr.gimbal is None and fr.flight is None and fr.relative_altitude is None  # no XMP
        assert fr.gnss is not None and fr.capture_time.isoformat() == f["time"]
        with Image.open(path) as im:
            assert "xmp" not in im.info
            ex = im.getexif().get_ifd(0x8769)
        # the focal-plane resolution gives the true focal length in pixels
        assert ex[0xA210] == 2  # inch
        assert float(ex[0x920A]) * float(ex[0xA20E]) / 25.4 == pytest.approx(cam.fx, rel=1e-6)
    fixes = read_gnss_csv(flight.gnss_csv)
    assert list(fixes) == flight.frame_names and all(fx.yaw is None for fx in fixes.values())
    assert read_camera_file(flight.camera_json).fx == pytest.approx(cam.fx)


def test_sensor_database_knows_the_compact_camera() -> None:
    """The compact style's sensor width is the one in the sensor database, so a flight
    without the focal-plane fields gets the true focal length from the database."""
    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "cameras" / "sensor_data.json"
    if not path.is_file():
        pytest.skip(f"sensor database not found at {path}")
    assert json.loads(path.read_text())[COMPACT_MODEL] == COMPACT_SENSOR_WIDTH_MM


def test_markers_of_a_fixed_wing_flight(flight) -> None:
    """Markers sighted in banked frames project through the true (tilted) pose."""
    scene = flight.scene
    markers = {m.id: m for m in scene.markers}
    frames = {f.name: f for f in flight.frames}
    assert len(flight.observations) > len(markers)
    for mid, name, u, v in flight.observations:
        m, f = markers[mid], frames[name]
        Xc = (np.array([m.x, m.y, m.z]) - f.C) @ f.R.T
        assert np.abs(flight.camera.project(Xc[None])[0] - (u, v)).max() < 1e-6


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_cli_fixed_wing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--platform", "fixed-wing", "--relief", "15", "--frames", "8", "--strips", "2",
            "--width", "320", "--height", "240", "--markers", "4", "--seed", "6",
            "--no-camera-file", "--no-focal-plane", "--progress", "none"]
    rc = main(["simulate", str(tmp_path / "a"), *args, "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["platform"] == "fixed-wing" and summary["camera"] is None
    out = tmp_path / "a"
    assert not (out / "camera.json").exists() and (out / "gnss.csv").exists()
    doc = json.loads((out / "truth" / "poses.json").read_text())
    params = doc["params"]
    assert params["platform"] == "fixed-wing" and params["relief_m"] == 15.0
    assert (params["forward_overlap"], params["side_overlap"], params["altitude_m"]) == (0.6, 0.3, 80.0)
    assert any(f["phase"] == "turn" for f in doc["frames"]) and doc["scene"]["far_ground"]
    with Image.open(out / "images" / "SIM_0001.JPG") as im:
        ex = im.getexif().get_ifd(0x8769)
    assert 0x920A in ex and 0xA20E not in ex and 0xA405 not in ex
    # the same options give the same files
    assert main(["simulate", str(tmp_path / "b"), *args, "-q"]) == 0
    a, b = _files(out), _files(tmp_path / "b")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    # too few frames for the turns: a one-line error, nothing written
    rc = main(["simulate", str(tmp_path / "c"), "--platform", "fixed-wing", "--frames", "5"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "too few" in err[0] and not (tmp_path / "c" / "images").exists()
