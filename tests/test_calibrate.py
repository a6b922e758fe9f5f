"""``zedmap calibrate``: self-calibration of a camera whose principal point and distortion are wrong."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from zedmap_gis.frames.intrinsics import read_camera_file, write_camera_file
from zedmap_gis.model import CameraModel
from zedmap_gis.simulate import SimParams, simulate


@pytest.fixture(scope="module")
def offset_flight(tmp_path_factory: pytest.TempPathFactory):
    """Two serpentine strips from a camera 14 px / -9 px off centre with a barrel distortion."""
    out = tmp_path_factory.mktemp("offset_flight")
    params = SimParams(frames=14, strips=2, width=1024, height=768, seed=3, principal_offset_px=(14.0, -9.0),
                       distortion=(-0.06, 0.01, 0.0, 0.0, 0.0))
    return simulate(out, params)


def _exif_like_guess(truth: CameraModel, path: Path) -> CameraModel:
    """What an EXIF guess gives, written to ``path``: the right focal length, the principal
    point at the centre, no distortion."""
    guess = CameraModel(truth.width, truth.height, truth.fx, truth.fy, (truth.width - 1) / 2,
                        (truth.height - 1) / 2, 0.0, 0.0, 0.0, 0.0, 0.0)
    write_camera_file(path, guess)
    return guess


def test_calibrate_recovers_the_principal_point_and_distortion(offset_flight, tmp_path: Path) -> None:
    truth = read_camera_file(offset_flight.camera_json)
    guess = _exif_like_guess(truth, tmp_path / "guess.json")
    out = tmp_path / "calib"
    proc = subprocess.run(
        [sys.executable, "-m", "zedmap_gis.cli", "calibrate", str(offset_flight.images_dir), "-o", str(out),
         "--camera", str(tmp_path / "guess.json"), "--gnss", str(offset_flight.gnss_csv), "--progress", "none"],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "principal point" in proc.stdout
    cam = read_camera_file(out / "camera.json")
    assert abs(cam.cx - truth.cx) < 3.0 and abs(cam.cy - truth.cy) < 3.0, (cam.cx, cam.cy, truth.cx, truth.cy)
    assert abs(cam.k1 - truth.k1) < 0.015, (cam.k1, truth.k1)
    assert cam.fx == pytest.approx(guess.fx)  # the focal length is not estimated by default
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["adjustment"]["rmse_final_px"] < 0.8 * doc["adjustment"]["rmse_initial_px"]  # 0.184 -> 0.124 px
    assert doc["gnss_agreement_after"]["rmse_xy_m"] <= doc["gnss_agreement_before"]["rmse_xy_m"] + 0.05


def test_calibrate_rejects_unknown_intrinsics(offset_flight, tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "zedmap_gis.cli", "calibrate", str(offset_flight.images_dir), "-o",
         str(tmp_path / "c"), "--intrinsics", "cx,skew"],
        capture_output=True, text=True,
    )
    assert proc.returncode != 0
    assert "--intrinsics" in proc.stderr and "skew" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_a_calibrated_camera_brings_brighton_closer_to_its_reference(tmp_path: Path) -> None:
    """Real data: Brighton's intrinsics are guessed from EXIF; calibrated from the flight itself,
    the next run's cloud lies closer to the independent reference model (measured: median
    distance after the vertical shift 0.338 -> 0.141 m, vertical offset -2.99 -> -2.19 m)."""
    import laspy
    import numpy as np
    from conftest import data_dir

    from zedmap_gis.metrics.cloud import cloud_to_cloud

    images = data_dir("brighton_beach") / "images"
    ref_las = laspy.read(str(data_dir("brighton_beach") / "reference_model.laz"))
    ref = np.column_stack([ref_las.x, ref_las.y, ref_las.z])

    def zedmap(*args: str) -> None:
        proc = subprocess.run([sys.executable, "-m", "zedmap_gis.cli", *args, "--progress", "none", "-q"],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr

    zedmap("calibrate", str(images), "-o", str(tmp_path / "calib"))
    cam = read_camera_file(tmp_path / "calib" / "camera.json")
    assert abs(cam.cy - (cam.height - 1) / 2) > 10  # Brighton's principal point is well off centre
    zedmap("run", str(images), "-o", str(tmp_path / "out"), "--camera", str(tmp_path / "calib" / "camera.json"))
    las = laspy.read(str(tmp_path / "out" / "points.laz"))
    est = np.column_stack([las.x, las.y, las.z])
    c2c = cloud_to_cloud(est, ref, align="vertical")
    assert c2c["aligned"]["median"] < 0.25, c2c["aligned"]  # 0.338 m with the EXIF guess
    assert abs(c2c["vertical_offset"]) < 2.6, c2c["vertical_offset"]  # -2.99 m with the EXIF guess


def test_run_self_calibrate_maps_with_the_calibrated_camera(offset_flight, tmp_path: Path) -> None:
    """``zedmap run --self-calibrate``: the calibration goes to OUT/calibration/, and the map
    is made with it (the final cameras carry its principal point)."""
    truth = read_camera_file(offset_flight.camera_json)
    _exif_like_guess(truth, tmp_path / "guess.json")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "zedmap_gis.cli", "run", str(offset_flight.images_dir), "-o", str(out),
         "--self-calibrate", "--camera", str(tmp_path / "guess.json"), "--gnss", str(offset_flight.gnss_csv),
         "--width", "512", "--progress", "none"],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "principal point" in proc.stdout and (out / "calibration" / "camera.json").is_file()
    used = json.loads((out / "used_config.json").read_text())
    assert Path(used["input"]["camera"]) == (out / "calibration" / "camera.json").resolve()
    poses = json.loads((out / "poses.json").read_text())["frames"]
    assert poses and all(abs(f["camera"]["cx"] - truth.cx) < 3.0 for f in poses)
    assert (out / "dsm.tif").is_file() and (out / "points.laz").is_file()
