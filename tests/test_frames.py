"""Frame ingestion: EXIF/XMP on real drone images, GNSS CSVs, camera files, bad input."""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from synthetic_images import write_jpeg

from zedmap_gis.errors import FrameError, ZedmapError
from zedmap_gis.frames import read_camera_file, read_frame, read_gnss_csv, resolve_camera
from zedmap_gis.frames.exif import parse_dji_xmp
from zedmap_gis.frames.gnss_csv import write_gnss_csv
from zedmap_gis.frames.intrinsics import camera_from_exif, write_camera_file
from zedmap_gis.georef.crs import GeoConverter, resolve_crs, utm_epsg
from zedmap_gis.model import CameraModel, GnssFix


def test_brighton_exif_and_dji_xmp(brighton: Path) -> None:
    frames = [read_frame(p) for p in sorted(brighton.glob("*.JPG"))]
    assert len(frames) == 18
    for f in frames:
        assert (f.width, f.height) == (4000, 2250)
        assert f.gnss is not None and f.gnss.source == "exif"
        assert 46.8 < f.gnss.lat < 46.9 and -92.1 < f.gnss.lon < -91.9
        assert 190 < f.gnss.altitude < 205
        assert 39.0 < f.relative_altitude < 41.0
        assert f.gimbal is not None and f.gimbal.pitch == pytest.approx(-89.95, abs=0.1)
        assert f.flight is not None
        assert f.make == "DJI" and f.model == "FC300S"
        assert f.focal_mm == pytest.approx(3.61)
        assert f.focal_35mm == 20
        assert isinstance(f.capture_time, datetime)
    first = frames[0]
    # DJI_0018: GPS 46 50' 33.3855" N, 91 59' 40.4156" W, 198.309 m, gimbal yaw +45.
    assert first.gnss.lat == pytest.approx(46 + 50 / 60 + 33.3855 / 3600, abs=1e-7)
    assert first.gnss.lon == pytest.approx(-(91 + 59 / 60 + 40.4156 / 3600), abs=1e-7)
    assert first.gnss.altitude == pytest.approx(198.309)
    assert first.gimbal.yaw == pytest.approx(45.0)
    assert first.relative_altitude == pytest.approx(39.8)
    # Intrinsics from the sensor database ("DJI FC300S": 6.16 mm wide), 4000 px.
    cam = camera_from_exif(first)
    assert cam.guessed and cam.source.startswith("exif-sensor-database") and "DJI FC300S" in cam.source
    assert cam.fx == pytest.approx(3.61 / 6.16 * 4000)
    assert (cam.cx, cam.cy) == (1999.5, 1124.5)


def test_toledo_exif_without_xmp(toledo: Path) -> None:
    frames = [read_frame(p) for p in sorted(toledo.glob("*.JPG"))]
    assert len(frames) == 22
    for f in frames:
        # EXIF says 1800x2400 but the stored pixels are 2400x1800: pixels win, with a warning.
        assert (f.width, f.height) == (2400, 1800)
        assert any("EXIF says 1800x2400" in w for w in f.warnings)
        assert f.gnss is not None and 41.5 < f.gnss.lat < 41.6
        assert 110 < f.gnss.altitude < 130
        assert f.relative_altitude is None and f.gimbal is None
        cam = resolve_camera(f, None)
        assert cam.guessed and cam.fx == pytest.approx(3.61 / 6.17 * 2400)
    # Capture times increase with the file names.
    times = [f.capture_time for f in frames]
    assert times == sorted(times)


def test_utm_zone_and_projection() -> None:
    assert utm_epsg(46.84, -91.99) == 32615
    assert utm_epsg(41.54, -83.69) == 32617
    assert utm_epsg(-33.9, 18.4) == 32734
    assert utm_epsg(60.0, 5.0) == 32632  # Norway exception
    crs = resolve_crs("auto", 47.07, 15.44)
    assert crs.to_epsg() == 32633
    g = GeoConverter(crs)
    xyz = g.to_projected(47.07, 15.44, 400.0)[0]
    lat, lon = g.to_geographic(xyz[0:1], xyz[1:2])
    assert lat[0] == pytest.approx(47.07, abs=1e-9) and lon[0] == pytest.approx(15.44, abs=1e-9)
    assert xyz[2] == 400.0
    with pytest.raises(ZedmapError, match="not a projected"):
        resolve_crs("EPSG:4326")
    with pytest.raises(ZedmapError, match="unknown CRS"):
        resolve_crs("EPSG:999999")


def test_xmp_parsing_attribute_and_element_forms() -> None:
    attr = '<rdf:Description drone-dji:RelativeAltitude="+39.80" drone-dji:GimbalYawDegree="-12.5" ' \
           'drone-dji:GimbalPitchDegree="-89.90" drone-dji:GimbalRollDegree="+0.00"/>'
    rel, gimbal, flight, _ = parse_dji_xmp(attr)
    assert rel == pytest.approx(39.8) and gimbal.yaw == pytest.approx(-12.5) and flight is None
    elem = "<drone-dji:RelativeAltitude>61.2</drone-dji:RelativeAltitude>" \
           "<drone-dji:FlightYawDegree>90.0</drone-dji:FlightYawDegree>"
    rel, gimbal, flight, _ = parse_dji_xmp(elem)
    assert rel == pytest.approx(61.2) and flight.yaw == 90.0 and gimbal is None


def test_gnss_csv_round_trip_and_override(tmp_path: Path) -> None:
    fixes = {"a.jpg": GnssFix(47.1, 15.4, 401.5, "csv", 90.0), "b.jpg": GnssFix(47.2, 15.5, 399.0, "csv")}
    p = tmp_path / "gnss.csv"
    write_gnss_csv(p, fixes)
    back = read_gnss_csv(p)
    assert back["a.jpg"].lat == pytest.approx(47.1) and back["a.jpg"].yaw == pytest.approx(90.0)
    assert back["b.jpg"].yaw is None and back["b.jpg"].altitude == pytest.approx(399.0)
    # Aliased headers and semicolons.
    q = tmp_path / "alt.csv"
    q.write_text("Filename;Latitude;Longitude;Altitude\nx.jpg;1.5;2.5;100\n")
    assert read_gnss_csv(q)["x.jpg"].lon == pytest.approx(2.5)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("image,lat,lon\na.jpg,1,2\n", "lacks column"),
        ("image,lat,lon,alt\na.jpg,north,2,3\n", "line 2"),
        ("image,lat,lon,alt\na.jpg,95,2,3\n", "out of range"),
    ],
)
def test_gnss_csv_errors_name_file_and_problem(tmp_path: Path, text: str, message: str) -> None:
    p = tmp_path / "gnss.csv"
    p.write_text(text)
    with pytest.raises(ZedmapError, match=message) as exc:
        read_gnss_csv(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_camera_file_round_trip_and_errors(tmp_path: Path) -> None:
    cam = CameraModel(4000, 3000, 2300.0, 2301.0, 1999.5, 1499.5, k1=-0.01, k2=0.002, p1=1e-4)
    p = tmp_path / "camera.json"
    write_camera_file(p, cam)
    back = read_camera_file(p)
    assert (back.width, back.height, back.fx, back.k1, back.p1) == (4000, 3000, 2300.0, -0.01, 1e-4)
    assert not back.guessed
    # Missing keys are named.
    d = json.loads(p.read_text())
    del d["k2"], d["cy"]
    p.write_text(json.dumps(d))
    with pytest.raises(ZedmapError, match=r"lacks key\(s\): cy, k2"):
        read_camera_file(p)
    p.write_text("{not json")
    with pytest.raises(ZedmapError, match="not valid JSON"):
        read_camera_file(p)


def test_camera_file_rescaled_to_frame_size(tmp_path: Path) -> None:
    write_jpeg(tmp_path / "a.jpg", size=(400, 300))
    frame = read_frame(tmp_path / "a.jpg")
    cam = CameraModel(4000, 3000, 2300.0, 2300.0, 1999.5, 1499.5)
    scaled = resolve_camera(frame, cam)
    assert scaled.width == 400 and scaled.fx == pytest.approx(230.0)
    assert scaled.cx == pytest.approx(199.5)
    wrong = CameraModel(4000, 2250, 2300.0, 2300.0, 1999.5, 1124.5)
    with pytest.raises(ZedmapError, match="camera file is for 4000x2250"):
        resolve_camera(frame, wrong)


def test_exif_35mm_fallback_then_default_focal_ratio(tmp_path: Path) -> None:
    write_jpeg(tmp_path / "a.jpg", size=(400, 300), focal_mm=None, focal_35=24, model="UNKNOWN")
    cam = resolve_camera(read_frame(tmp_path / "a.jpg"), None)
    assert cam.source.startswith("exif-35mm") and cam.fx == pytest.approx(24 / np.hypot(36, 24) * 500)
    # No focal length at all: 0.85 x the long side, guessed, never an error.
    write_jpeg(tmp_path / "b.jpg", size=(400, 300), focal_mm=None, focal_35=None)
    cam = resolve_camera(read_frame(tmp_path / "b.jpg"), None)
    assert cam.guessed and cam.source.startswith("default-focal-ratio") and cam.fx == pytest.approx(340.0)


def test_bad_frames_raise_frame_error(tmp_path: Path) -> None:
    good = write_jpeg(tmp_path / "good.jpg", size=(640, 480))
    data = good.read_bytes()
    truncated = tmp_path / "truncated.jpg"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(FrameError, match="truncated or corrupt") as exc:
        read_frame(truncated)
    assert str(truncated) in str(exc.value)
    fake = tmp_path / "notes.jpg"
    fake.write_text("this is not an image")
    with pytest.raises(FrameError, match="not an image"):
        read_frame(fake)
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(FrameError, match="empty"):
        read_frame(empty)
    with pytest.raises(FrameError, match="no such file"):
        read_frame(tmp_path / "missing.jpg")


def test_image_without_exif_is_read_with_a_warning(tmp_path: Path) -> None:
    p = write_jpeg(tmp_path / "plain.jpg", exif=False)
    f = read_frame(p)
    assert f.gnss is None and f.capture_time is None
    assert any("no EXIF" in w for w in f.warnings)


def test_tiff_frames_are_read(tmp_path: Path) -> None:
    from PIL import Image

    img = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    p = tmp_path / "frame.tif"
    Image.fromarray(img).save(p)
    f = read_frame(p)
    assert (f.width, f.height) == (160, 120)
    from zedmap_gis.frames import load_rgb

    assert load_rgb(p).shape == (120, 160, 3)
    assert load_rgb(p, width=80).shape == (60, 80, 3)
