"""The zedmap CLI: help, exit codes, one-line errors, stream ingestion with bad frames."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from synthetic_images import write_jpeg

ZEDMAP = str(Path(sys.executable).with_name("zedmap"))


def zedmap(*args: str, check: bool = False) -> subprocess.CompletedProcess[str]:
    return subprocess.run([ZEDMAP, *args], capture_output=True, text=True, check=check, timeout=600)


def test_help_lists_commands_with_examples() -> None:
    out = zedmap("--help", check=True).stdout
    for cmd in ("run", "watch", "plugins"):
        assert cmd in out
    assert "examples:" in out
    run_help = zedmap("run", "--help", check=True).stdout
    assert "--stop-after" in run_help and "examples:" in run_help and "--gnss" in run_help


def _one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("zedmap: error:")]
    assert len(errors) == 1, proc.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    _one_line_error(zedmap("run", str(tmp_path / "empty"), "-o", str(tmp_path / "out")), "empty", "empty")
    assert not (tmp_path / "out").exists()  # nothing written for a user error


def test_folder_without_images(tmp_path: Path) -> None:
    d = tmp_path / "docs"
    d.mkdir()
    (d / "notes.txt").write_text("hello")
    _one_line_error(zedmap("run", str(d), "-o", str(tmp_path / "out")), str(d), "no JPEG or TIFF")


def test_missing_folder_and_bad_files(tmp_path: Path) -> None:
    _one_line_error(zedmap("run", str(tmp_path / "nope"), "-o", str(tmp_path / "o")), "not found")
    d = tmp_path / "imgs"
    d.mkdir()
    write_jpeg(d / "a.jpg")
    _one_line_error(zedmap("run", str(d), "-o", str(tmp_path / "o"), "--gnss", str(tmp_path / "x.csv")),
                    "x.csv", "GNSS CSV not found")
    cam = tmp_path / "camera.json"
    cam.write_text('{"fx": 100, "fy": 100}')
    _one_line_error(zedmap("run", str(d), "-o", str(tmp_path / "o"), "--camera", str(cam)),
                    "camera.json", "lacks key")
    _one_line_error(zedmap("run", str(d), "-o", str(tmp_path / "o"), "--matcher", "surf"),
                    "no matcher named 'surf'")


def test_bad_frames_in_a_stream_are_skipped_and_reported(tmp_path: Path) -> None:
    d = tmp_path / "imgs"
    d.mkdir()
    from datetime import datetime, timedelta

    t0 = datetime(2024, 5, 1, 12)
    for i in range(6):
        write_jpeg(d / f"IMG_{i}.jpg", size=(320, 240), lat=47.07 + i * 1e-4,
                   time=t0 + timedelta(seconds=2 * i), seed=i)
    good = (d / "IMG_1.jpg").read_bytes()
    (d / "IMG_9_truncated.jpg").write_bytes(good[: len(good) // 3])
    (d / "IMG_8_fake.jpg").write_text("not a jpeg")
    write_jpeg(d / "IMG_7_small.jpg", size=(200, 120), lat=47.0712, time=t0 + timedelta(seconds=30))
    csv = tmp_path / "gnss.csv"
    csv.write_text("image,lat,lon,alt\nIMG_0.jpg,47.07,15.44,400\nGHOST.jpg,47.1,15.4,400\n")
    out = tmp_path / "out"
    proc = zedmap("run", str(d), "-o", str(out), "--stop-after", "clusters", "--flight-height", "60",
                  "--gnss", str(csv))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "IMG_9_truncated.jpg" in proc.stderr and "truncated or corrupt" in proc.stderr
    assert "IMG_8_fake.jpg" in proc.stderr and "not an image" in proc.stderr
    assert "IMG_7_small.jpg" in proc.stderr and "200x120" in proc.stderr
    assert "GHOST.jpg" in proc.stderr and "gnss.csv" in proc.stderr
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["frames_used"] == 6
    assert {Path(s["path"]).name for s in summary["frames_skipped"]} == {
        "IMG_9_truncated.jpg", "IMG_8_fake.jpg", "IMG_7_small.jpg"}
    events = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "frame_skipped" for e in events) == 3
    used = json.loads((out / "used_config.json").read_text())
    assert used["input"]["flight_height"] == 60.0


def _ogr_features(path: Path) -> list[dict] | None:
    """Read a vector file with GDAL/OGR (Debian's python3-gdal, as QGIS uses), or None."""
    if not Path("/usr/bin/python3").exists():
        return None
    code = (
        "import json,sys\nfrom osgeo import ogr\nds=ogr.Open(sys.argv[1])\nlyr=ds.GetLayer(0)\n"
        "print(json.dumps([{'props': f.items(), 'type': f.GetGeometryRef().GetGeometryName(),"
        " 'area': f.GetGeometryRef().GetArea()} for f in lyr]))"
    )
    proc = subprocess.run(["/usr/bin/python3", "-c", code, str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        return None
    return json.loads(proc.stdout)


@pytest.mark.parametrize("dataset", ["toledo", "brighton_beach"])
def test_real_flights_ingest_and_cluster(dataset: str, tmp_path: Path) -> None:
    from conftest import data_dir

    images = data_dir(dataset) / "images"
    out = tmp_path / "out"
    proc = zedmap("run", str(images), "-o", str(out), "--stop-after", "clusters", "--match-scale", "0.25")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "run_summary.json").read_text())
    n = len(list(images.glob("*.JPG")))
    assert summary["frames_used"] == n and not summary["frames_skipped"]
    clusters = summary["clusters"]
    assert len(clusters) >= 3
    assert sum(len(c["frames"]) for c in clusters) == n
    for c in clusters:
        assert c["middle"] in c["window"] and len(c["window"]) == min(3, len(c["frames"]))
    gj = json.loads((out / "clusters.geojson").read_text())
    feats = gj["features"]
    assert len(feats) == n  # every frame has a footprint polygon
    assert {f["properties"]["cluster"] for f in feats} == {c["id"] for c in clusters}
    assert sum(f["properties"]["middle"] for f in feats) == len(clusters)
    for f in feats:
        assert f["geometry"]["type"] == "Polygon"
        lon, lat = f["geometry"]["coordinates"][0][0]
        assert -100 < lon < -80 and 40 < lat < 47  # WGS84 lon/lat (RFC 7946)
    assert gj["zedmap"]["project_crs"] in ("EPSG:32615", "EPSG:32617")
    ogr = _ogr_features(out / "clusters.geojson")
    if ogr is None:
        if shutil.which("qgis_process.bin") or Path("/usr/bin/qgis_process.bin").exists():
            pytest.fail("GDAL's Python bindings should be present with QGIS")
        pytest.skip("GDAL/OGR (python3-gdal) not installed: GeoJSON checked structurally only")
    assert len(ogr) == n and all(o["type"] == "POLYGON" and o["area"] > 0 for o in ogr)
    assert {o["props"]["cluster"] for o in ogr} == {c["id"] for c in clusters}


def test_demo_maps_the_simulated_flight_and_reports_its_accuracy(tmp_path: Path) -> None:
    """The README's main command, on a smaller flight: products exist and the accuracy is real."""
    proc = zedmap("demo", "-o", str(tmp_path / "demo"), "--frames", "6", "--strips", "1", "--width", "640")
    assert proc.returncode == 0, proc.stderr
    assert "accuracy against the simulator's ground truth" in proc.stdout
    acc = json.loads((tmp_path / "demo" / "demo_accuracy.json").read_text())
    for name in ("dsm.tif", "ortho.tif", "points.laz", "report.html"):
        assert (tmp_path / "demo" / "map" / name).is_file(), name
    assert acc["poses"]["relative_rmse_m"] < 0.1  # metres after a similarity, 60 m up
    assert acc["dsm_shape_vs_truth"]["aligned"]["nmad"] < 3 * acc["gsd_m"]
    floor = acc["dsm_shape_floor"]["aligned"]  # a flawless DSM on the same grid
    assert floor["nmad"] < 0.1 * acc["gsd_m"] and floor["rmse"] < 0.5 * acc["dsm_shape_vs_truth"]["aligned"]["rmse"]
    seen = acc["dsm_completeness_of_seen"]
    assert seen["frames"] >= 1 and seen["seen_cells"] > 1000
    assert seen["completeness_of_seen"] > 0.8
    assert acc["markers"]["separations"]["n_pairs"] >= 1
    # Every frame has a final pose: adjusted in a window, or localized by PnP on its tie-points.
    doc = json.loads((tmp_path / "demo" / "map" / "poses.json").read_text())
    assert len(doc["frames"]) == 6
    assert {f["status"] for f in doc["frames"]} <= {"window", "anchor", "localized"}
