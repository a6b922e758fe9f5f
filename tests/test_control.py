"""Ground control points (``control.gcp``): the final similarity, the GCP-list checks,
the config section, and a whole run on the simulator checked against its truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zedmap_gis.cli import main
from zedmap_gis.config import load_config
from zedmap_gis.errors import ConfigError, ZedmapError
from zedmap_gis.georef import ControlObservation, GeorefObservation, estimate_similarity
from zedmap_gis.georef.control import choose_control_points, load_ground_control, spread_markers
from zedmap_gis.metrics import parse_gcp_list, read_poses
from zedmap_gis.plugins import load_registry


# --------------------------------------------------------------------------
# The similarity with control points
# --------------------------------------------------------------------------
def _scene(seed: int = 3, bad: float = 0.0, gnss_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)):
    """A model frame that is the world tilted by 0.4 deg, scaled 1.02 and shifted;
    noisy GNSS at 12 camera centres, noisy nadir attitudes, and 5 exact control points
    (the first one ``bad`` metres off in height)."""
    rng = np.random.default_rng(seed)
    R_true = Rotation.from_rotvec(np.radians([0.3, -0.25, 5.0])).as_matrix()
    s_true, t_true = 1.02, np.array([3.0, -2.0, 1.5])

    def to_model(w: np.ndarray) -> np.ndarray:
        return (np.asarray(w) - t_true) @ R_true / s_true

    centres = np.array([[x, y, 60.0] for x in (-40, -20, 0, 20, 40, 60) for y in (-15, 15)], float)
    obs = []
    for c in centres:
        gnss = c + rng.normal(0, [2.0, 2.0, 3.0]) + np.asarray(gnss_bias)
        axis_w = np.array([0.0, 0.0, -1.0])
        axis_prior = Rotation.from_rotvec(np.radians(rng.normal(0, 0.2, 3))).apply(axis_w)
        obs.append(GeorefObservation(center_model=to_model(c), gnss_world=gnss,
                                     axis_model=axis_w @ R_true, axis_prior=axis_prior,
                                     axis_sigma=np.radians(0.5)))
    gcp_w = np.array([[-45, -25, 2.0], [65, -22, 0.5], [60, 25, 4.0], [-40, 22, 1.0], [10, 0, 6.0]], float)
    control = []
    for k, w in enumerate(gcp_w):
        surveyed = w + (np.array([0, 0, bad]) if k == 0 else 0.0)
        control.append(ControlObservation(name=f"G{k}", model=to_model(w), world=surveyed,
                                          sigma_xy=0.03, sigma_z=0.05))
    check = np.array([[-20, 10, 3.0], [30, -10, 8.0], [50, 5, 0.0]], float)
    return obs, control, (R_true, s_true, t_true), to_model, check


def _tilt_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle (degrees) between the estimated and true vertical."""
    z_est, z_true = R_est.T @ np.array([0, 0, 1.0]), R_true.T @ np.array([0, 0, 1.0])
    return float(np.degrees(np.arccos(np.clip(z_est @ z_true, -1, 1))))


def test_control_points_fix_the_tilt_that_gnss_and_attitudes_leave() -> None:
    obs, control, (R_true, s_true, _), to_model, check = _scene()
    sim0, st0 = estimate_similarity(obs, 2.0, 3.0)
    sim1, st1 = estimate_similarity(obs, 2.0, 3.0, control=control)
    err0 = np.abs(sim0.apply(to_model(check)) - check)
    err1 = np.abs(sim1.apply(to_model(check)) - check)
    # GNSS + attitudes: metres off (GNSS noise) and a tilt of several hundredths of a degree.
    assert err0.max() > 0.3
    # With five exact control points the check points land within centimetres.
    assert err1.max() < 0.02, err1
    assert _tilt_deg(sim1.R, R_true) < 0.01 < _tilt_deg(sim0.R, R_true)
    assert abs(sim1.s - s_true) < 1e-3
    c = st1["control"]
    assert c["points"] == 5 and c["used"] == 5
    assert c["rmse_z_m"] < 0.01 and c["rmse_xy_m"] < 0.01
    assert set(c["residuals"]) == {f"G{k}" for k in range(5)}
    assert "control" not in st0


def test_a_wrongly_surveyed_control_point_is_rejected_and_reported() -> None:
    obs, control, _, to_model, check = _scene(bad=1.0)
    sim, st = estimate_similarity(obs, 2.0, 3.0, control=control, control_k=4.0)
    c = st["control"]
    assert c["used"] == 4
    assert c["residuals"]["G0"]["used"] is False
    assert abs(c["residuals"]["G0"]["dz"] + 1.0) < 0.05  # the fit of the others puts it 1 m below its survey
    assert np.abs(sim.apply(to_model(check)) - check).max() < 0.03
    # Without rejection (a huge threshold) the wrong height tilts the map.
    sim_all, st_all = estimate_similarity(obs, 2.0, 3.0, control=control, control_k=1e9)
    assert st_all["control"]["used"] == 5
    assert np.abs(sim_all.apply(to_model(check)) - check).max() > 0.1


def test_a_constant_gnss_offset_is_estimated_with_control() -> None:
    """GNSS heights 25 m off (another vertical datum): with control points the offset is
    estimated and reported, and neither pulls the fit nor gets the fixes rejected."""
    obs, control, _, to_model, check = _scene(gnss_bias=(1.0, -0.5, 25.0))
    sim, st = estimate_similarity(obs, 2.0, 3.0, control=control)
    assert np.abs(sim.apply(to_model(check)) - check).max() < 0.02
    off = st["control"]["gnss_offset_m"]
    assert abs(off[2] - 25.0) < 2.0 and abs(off[0] - 1.0) < 1.5
    assert st["used"] == len(obs) and st["rmse_z_m"] < 6.0  # after removing the offset
    _, st0 = estimate_similarity(obs, 2.0, 3.0)
    assert "control" not in st0 and st0["rmse_z_m"] < 6.0  # GNSS alone follows the offset


def test_three_control_points_are_never_rejected_below_three() -> None:
    obs, control, *_ = _scene(bad=1.0)
    _, st = estimate_similarity(obs, 2.0, 3.0, control=control[:3], control_k=0.1)
    assert st["control"]["used"] == 3


# --------------------------------------------------------------------------
# GCP list and config
# --------------------------------------------------------------------------
GCP_TEXT = """EPSG:32633
533000.0 5212000.0 350.0 100 200 a.jpg G1
533000.0 5212000.0 350.0 110 210 b.jpg G1
533050.0 5212020.0 352.0 300 400 a.jpg G2
533080.0 5212060.0 351.0 500 100 b.jpg G3
"""


def test_load_ground_control_checks_the_check_points(tmp_path: Path) -> None:
    p = tmp_path / "gcp.txt"
    p.write_text(GCP_TEXT)
    gc = load_ground_control(p, ["G2"])
    assert gc.control_names == ["G1", "G3"]
    with pytest.raises(ZedmapError, match=r"gcp\.txt.*check point\(s\) G9 not in the GCP list"):
        load_ground_control(p, ["G9"])
    with pytest.raises(ZedmapError, match="none is left for control"):
        load_ground_control(p, ["G1", "G2", "G3"])
    with pytest.raises(ZedmapError, match="GCP list not found"):
        load_ground_control(tmp_path / "missing.txt")


def test_control_config_section(tmp_path: Path) -> None:
    reg = load_registry()
    (tmp_path / "gcp.txt").write_text(GCP_TEXT)
    cfg_file = tmp_path / "run.toml"
    cfg_file.write_text('[control]\ngcp = "gcp.txt"\ncheck_points = ["G2"]\nsigma_z = 0.1\n')
    cfg = load_config(reg, cfg_file)
    assert Path(cfg.control.gcp) == (tmp_path / "gcp.txt").resolve()
    assert cfg.control.check_points == ["G2"] and cfg.control.sigma_z == 0.1
    assert cfg.to_dict()["control"]["check_points"] == ["G2"]
    assert load_config(reg).control.gcp is None
    with pytest.raises(ConfigError, match="must be positive"):
        load_config(reg, None, {"control": {"sigma_xy": 0.0}})
    with pytest.raises(ConfigError, match="control"):
        load_config(reg, None, {"control": {"gcps": "x.txt"}})


def test_cli_names_a_bad_check_point_and_exits(tmp_path: Path, sim_flight, capsys) -> None:
    rc = main(["run", str(sim_flight.images_dir), "-o", str(tmp_path / "out"), "--progress", "none",
               "--gnss", str(sim_flight.gnss_csv), "--camera", str(sim_flight.camera_json),
               "--gcp", str(sim_flight.gcp_list), "--check-points", "NOPE"])
    assert rc != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert any("gcp_list.txt" in line and "NOPE" in line for line in err), err


def test_a_flight_without_gnss_is_georeferenced_by_its_control_points(tmp_path: Path, sim_flight) -> None:
    """``--no-gnss``: fixed triples in a local frame of arbitrary scale; five control points
    put it into the GCP list's CRS. The chain is one rigid block (the first window's
    levelling is a rotation, not a reflection), so one similarity places every camera."""
    sim = sim_flight
    gcp = parse_gcp_list(sim.gcp_list)
    control = choose_control_points(gcp, 5)
    checks = sorted(set(gcp.markers) - set(control))
    out = tmp_path / "out"
    rc = main(["run", str(sim.images_dir), "-o", str(out), "--progress", "none", "-q", "--no-gnss",
               "--camera", str(sim.camera_json), "--markers", str(sim.gcp_list),
               "--gcp", str(sim.gcp_list), "--check-points", ",".join(checks)])
    assert rc == 0
    poses = json.loads((out / "poses.json").read_text())
    assert poses["georeferenced"] and poses["crs"] == "EPSG:32633" and poses["metric"]
    assert all(np.linalg.det(np.array(f["R"])) > 0.99 for f in poses["frames"])
    err = _centre_errors(out, sim)
    assert len(err) >= 12
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.10
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["georef"]["control"]["used"] >= 4
    m = report["quality"]["markers"]
    assert m["n_measured"] >= 3 and m["absolute"]["rmse_z"] < 0.05 and m["absolute"]["rmse_xy"] < 0.05
    # The DSM lands on the true DSM without any alignment.
    from zedmap_gis.io import read_raster
    from zedmap_gis.metrics import compare_dsm

    res = compare_dsm(read_raster(out / "dsm.tif"), read_raster(sim.dsm), align="none")
    assert res["n_both_in_area"] > 10000
    assert res["raw"]["nmad"] < 0.15 and abs(res["raw"]["median"]) < 0.05, res["raw"]


# --------------------------------------------------------------------------
# A whole run on the simulator
# --------------------------------------------------------------------------
def _centre_errors(run_dir: Path, sim) -> np.ndarray:
    poses = read_poses(run_dir)
    return np.array([poses.frames[n].pose.C - sim.poses[n].C for n in poses.frames if n in sim.poses])


@pytest.fixture(scope="module")
def control_run(sim_flight, tmp_path_factory):
    """The shared simulated flight mapped with 4 spread markers as ground control (CLI)."""
    sim = sim_flight
    gcp = parse_gcp_list(sim.gcp_list)
    control = choose_control_points(gcp, 4)
    checks = sorted(set(gcp.markers) - set(control))
    out = tmp_path_factory.mktemp("control_run")
    rc = main(["run", str(sim.images_dir), "-o", str(out), "--progress", "none", "-q",
               "--gnss", str(sim.gnss_csv), "--camera", str(sim.camera_json), "--markers", str(sim.gcp_list),
               "--gcp", str(sim.gcp_list), "--check-points", ",".join(checks)])
    assert rc == 0
    return out, control, checks


def test_ground_control_run_is_accurate_in_absolute_terms(control_run, sim_flight) -> None:
    out, control, checks = control_run
    report = json.loads((out / "report.json").read_text())
    gc = report["run"]["georef"]["control"]
    assert gc["used"] >= 3 and set(gc["names"]) <= set(control)
    assert gc["check_points"] == checks
    assert gc["rmse_z_m"] < 0.05
    # Camera centres: GNSS alone leaves them metres off the truth (2 m / 3 m noise); the
    # control points bring them to a few centimetres.
    err = _centre_errors(out, sim_flight)
    assert len(err) >= 12
    assert np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))) < 0.05
    assert np.sqrt(np.mean(err[:, 2] ** 2)) < 0.05
    # Eq. 4 over the check points only: independent of the fit.
    m = report["quality"]["markers"]
    assert m["control"] == sorted(gc["names"])
    assert all(m["markers"][k]["status"] == "control" for k in gc["names"])
    measured = [k for k, v in m["markers"].items() if v["status"] == "measured"]
    assert measured and set(measured) <= set(checks)
    assert m["separations"]["n_markers"] == len(measured)
    assert m["absolute"]["rmse_z"] < 0.03
    assert m["separations"]["mean_err_z"] < 0.02
    # The target for Eq. 4 (0.5 % vertically, 1 % horizontally), on check points.
    assert m["separations"]["mean_rel_z"] < 0.5
    assert m["separations"]["mean_rel_xy"] < 1.0
    html = (out / "report.html").read_text()
    assert "Ground control" in html and "ground control points (left out of Eq. 4)" in html
    used = json.loads((out / "used_config.json").read_text())
    assert used["control"]["check_points"] == checks
    # markers.geojson: every marker at its surveyed place (WGS84), with its role and errors.
    layer = json.loads((out / "markers.geojson").read_text())
    feats = {f["properties"]["name"]: f for f in layer["features"]}
    assert set(feats) == set(control) | set(checks)
    gcp = parse_gcp_list(sim_flight.gcp_list)
    for name, f in feats.items():
        p = f["properties"]
        assert p["role"] in ("control", "check", "unmeasured", "rejected control")
        assert p["x"] == pytest.approx(gcp.markers[name][0]) and p["y"] == pytest.approx(gcp.markers[name][1])
        lon, lat = f["geometry"]["coordinates"]
        assert 14.0 < lon < 16.0 and 46.0 < lat < 48.0  # the simulator's scene (UTM 33N)
    roles = {n: f["properties"]["role"] for n, f in feats.items()}
    assert sorted(n for n, r in roles.items() if r == "control") == sorted(gc["names"])
    assert sorted(n for n, r in roles.items() if r == "check") == sorted(measured)
    for n in gc["names"] + measured:
        assert abs(feats[n]["properties"]["dz"]) < 0.05 and feats[n]["properties"]["n_views"] >= 2


def test_evaluate_leaves_the_run_s_control_points_out(control_run, sim_flight, capsys) -> None:
    out, _, checks = control_run
    names = json.loads((out / "poses.json").read_text())["ground_control"]
    assert len(names) >= 3
    rc = main(["evaluate", str(out / "dsm.tif"), "--markers", str(sim_flight.gcp_list), "--run", str(out), "--json"])
    assert rc == 0
    m = json.loads(capsys.readouterr().out)["markers"]
    assert m["control"] == names
    assert not set(names) & {k for k, v in m["markers"].items() if v["status"] == "measured"}
    assert m["separations"]["n_markers"] == m["n_measured"] <= len(checks)
    assert main(["evaluate", str(out / "dsm.tif"), "--markers", str(sim_flight.gcp_list), "--run", str(out)]) == 0
    assert "ground control" in capsys.readouterr().out


def test_demo_control_needs_three_markers(tmp_path: Path, capsys) -> None:
    assert main(["demo", "-o", str(tmp_path / "d"), "--control", "2", "--progress", "none"]) != 0
    assert "--control needs 0 (none) or at least 3 markers" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_spread_markers_picks_the_corners_first() -> None:
    pts = {"c": np.array([0.0, 0.0, 0.0]), "ne": np.array([50.0, 50.0, 0.0]), "sw": np.array([-50.0, -50.0, 0.0]),
           "nw": np.array([-50.0, 50.0, 0.0]), "se": np.array([50.0, -49.0, 0.0]), "n": np.array([0.0, 45.0, 0.0])}
    assert set(spread_markers(pts, 4)) == {"ne", "sw", "nw", "se"}
    assert spread_markers(pts, 10) == sorted(pts)


def test_demo_without_gnss_reports_what_it_can(tmp_path: Path, capsys) -> None:
    """A demo flight mapped without GNSS is in a local frame: the demo reports the camera
    centres after a similarity and says why it does not compare the DSM, instead of failing."""
    rc = main(["demo", "-o", str(tmp_path / "d"), "--frames", "6", "--strips", "1", "--width", "480",
               "--set", "input.use_gnss=false", "--progress", "none"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "after similarity alignment (local frame)" in out and "give it ground control" in out
    acc = json.loads((tmp_path / "d" / "demo_accuracy.json").read_text())
    assert "dsm_vs_truth" not in acc and "markers" not in acc
    assert acc["poses"]["relative_rmse_m"] < 0.10
