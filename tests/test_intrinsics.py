"""Intrinsics without a camera file: every step of the chain on copies of a real seneca frame
with EXIF fields edited (Pillow), the shipped sensor database and its make/model spellings,
and the whole seneca flight ingested with no camera file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from PIL import Image

from zedmap_gis.config import InputConfig
from zedmap_gis.flight import FlightState
from zedmap_gis.frames import read_frame, resolve_camera
from zedmap_gis.frames.intrinsics import DEFAULT_FOCAL_RATIO
from zedmap_gis.frames.sensors import database_size, lookup_sensor, sensor_key
from zedmap_gis.pipeline.ingest import Ingest
from zedmap_gis.progress import silent
from zedmap_gis.runlog import RunLog

MAKE, MODEL = 0x010F, 0x0110
EXIF_IFD, FOCAL, FOCAL_35, PIXEL_X, PIXEL_Y, FP_XRES, FP_YRES, FP_UNIT = (
    0x8769, 0x920A, 0xA405, 0xA002, 0xA003, 0xA20E, 0xA20F, 0xA210)
# seneca's EXIF: 4.3 mm, FocalPlaneXResolution 16393.44 px/inch for its 4000 px wide original;
# the files are 3600 px wide (a 90 % copy). The database: "Canon PowerShot ELPH 300 HS" 6.16 mm.
DENSITY_PX_MM = 16393.44262295082 / 25.4
DB_WIDTH_MM = 6.16


@pytest.fixture
def seneca() -> Path:
    from conftest import data_dir

    return data_dir("seneca") / "images"


def edited_copy(src: Path, dst: Path, width: int | None = 900, drop: tuple[int, ...] = (),
                ifd: dict[int, object] | None = None, ifd0: dict[int, object] | None = None) -> Path:
    """A copy of ``src`` (resized to ``width`` pixels, the aspect kept) with EXIF tags of the
    EXIF IFD dropped or set, and IFD0 tags (make, model) set or dropped (value ``None``)."""
    with Image.open(src) as im:
        ex = im.getexif()
        sub = ex.get_ifd(EXIF_IFD)
        for tag in drop:
            sub.pop(tag, None)
        for tag, value in (ifd or {}).items():
            sub[tag] = value
        for tag, value in (ifd0 or {}).items():
            if value is None:
                ex.pop(tag, None)
            else:
                ex[tag] = value
        out = im if width is None else im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
        out.save(dst, exif=ex, quality=90)
    return dst


def camera_of(path: Path):
    notes: list[str] = []
    return resolve_camera(read_frame(path), None, notes), notes


def test_focal_plane_resolution_scaled_to_the_file_width(seneca: Path, tmp_path: Path) -> None:
    src = seneca / "IMG_0537.jpg"
    cam, notes = camera_of(src)
    assert cam.source.startswith("exif-focal-plane") and cam.guessed and not notes
    # 4.3 mm x 645.4 px/mm at 4000 px, in a 3600 px file: 2497.7 px ...
    assert cam.fx == pytest.approx(4.3 * DENSITY_PX_MM * 3600 / 4000, rel=1e-9)
    assert cam.fy == cam.fx and (cam.cx, cam.cy) == (1799.5, 1349.5)
    # ... within 1 % of the sensor database's 6.16 mm (the tag implies 6.198 mm).
    assert cam.fx == pytest.approx(4.3 / DB_WIDTH_MM * 3600, rel=0.01)
    # A quarter-size copy (EXIF still says 4000 px wide): the focal length follows the pixels.
    small, _ = camera_of(edited_copy(src, tmp_path / "q.jpg", width=900))
    assert small.source.startswith("exif-focal-plane") and small.width == 900
    assert small.fx == pytest.approx(4.3 * DENSITY_PX_MM * 900 / 4000, rel=1e-9)


@pytest.mark.parametrize(("unit", "per_unit"), [(3, DENSITY_PX_MM * 10.0), (4, DENSITY_PX_MM),
                                                (5, DENSITY_PX_MM / 1000.0)])
def test_focal_plane_resolution_units(seneca: Path, tmp_path: Path, unit: int, per_unit: float) -> None:
    """FocalPlaneResolutionUnit 3 (cm), 4 (mm), 5 (um) as exiftool reads them; 2 (inch) above."""
    p = edited_copy(seneca / "IMG_0537.jpg", tmp_path / "u.jpg", ifd={FP_UNIT: unit, FP_XRES: per_unit})
    cam, _ = camera_of(p)
    assert cam.source.startswith("exif-focal-plane")
    assert cam.fx == pytest.approx(4.3 * DENSITY_PX_MM * 900 / 4000, rel=1e-6)


def test_a_focal_plane_resolution_contradicting_the_database_is_passed_over(seneca: Path, tmp_path: Path) -> None:
    # Twice the density (as a camera writing it for another image size would): a 3.1 mm sensor.
    p = edited_copy(seneca / "IMG_0537.jpg", tmp_path / "x.jpg", ifd={FP_XRES: 2 * 16393.44262295082})
    cam, notes = camera_of(p)
    assert cam.source.startswith("exif-sensor-database")
    assert any("FocalPlaneXResolution implies a 3.1 mm sensor" in n and "database is used" in n for n in notes)


def test_each_step_of_the_chain_on_a_real_frame(seneca: Path, tmp_path: Path) -> None:
    src = seneca / "IMG_0537.jpg"
    # (b) no FocalPlaneXResolution: the sensor database, 4.3 / 6.16 x 900 px.
    b, _ = camera_of(edited_copy(src, tmp_path / "b.jpg", drop=(FP_XRES, FP_YRES, FP_UNIT)))
    assert b.source == "exif-sensor-database (4.3 mm; Canon PowerShot ELPH 300 HS: 6.16 mm sensor)"
    assert b.fx == pytest.approx(4.3 / DB_WIDTH_MM * 900)
    # (c) a camera the database lacks, with a 35 mm equivalent: diagonal definition.
    c, notes = camera_of(edited_copy(src, tmp_path / "c.jpg", drop=(FP_XRES, FP_YRES, FP_UNIT),
                                     ifd={FOCAL_35: 24}, ifd0={MODEL: "PowerShot QX-9999"}))
    assert c.source.startswith("exif-35mm") and c.guessed
    assert c.fx == pytest.approx(24 / 43.2666 * (900 ** 2 + 675 ** 2) ** 0.5, rel=1e-4)
    assert any("not in the sensor database" in n for n in notes)
    # The 35 mm equivalent alone (no focal length in mm at all).
    c2, _ = camera_of(edited_copy(src, tmp_path / "c2.jpg", drop=(FOCAL, FP_XRES, FP_UNIT), ifd={FOCAL_35: 24}))
    assert c2.source.startswith("exif-35mm")
    # Last resort: nothing but the pixels. 0.85 x the long side, guessed; no error.
    d, _ = camera_of(edited_copy(src, tmp_path / "d.jpg", drop=(FOCAL, FOCAL_35, FP_XRES, FP_UNIT),
                                 ifd0={MAKE: None, MODEL: None}))
    assert d.source.startswith("default-focal-ratio") and d.guessed
    assert d.fx == pytest.approx(DEFAULT_FOCAL_RATIO * 900) and d.fx == d.fy


def test_make_and_model_spellings_find_the_database_entry(seneca: Path, tmp_path: Path) -> None:
    assert database_size() > 3600
    canon = "Canon PowerShot ELPH 300 HS"
    for make, model in [("Canon", "Canon PowerShot ELPH 300 HS"), ("Canon", "PowerShot ELPH 300 HS"),
                        ("CANON", "Canon Canon PowerShot ELPH 300 HS"),
                        ("Canon\x00\x00", " canon  powershot elph 300 hs\x00"), (None, "Canon PowerShot ELPH 300 HS")]:
        entry = lookup_sensor(make, model)
        assert entry is not None and entry.key == canon and entry.width_mm == DB_WIDTH_MM, (make, model)
    assert sensor_key("Canon", "Canon Canon PowerShot ELPH 300 HS") == sensor_key("Canon", "PowerShot ELPH 300 HS")
    assert lookup_sensor("NIKON CORPORATION", "NIKON D800").width_mm == 35.9
    assert lookup_sensor("NIKON CORPORATION", "COOLPIX S2800").key == "Nikon Coolpix S2800"
    assert lookup_sensor("Panasonic", "DMC-FZ200").key == "Panasonic Lumix DMC-FZ200"
    assert lookup_sensor("KONICA MINOLTA", "DiMAGE A2").key == "Konica-Minolta DiMAGE A2"
    assert lookup_sensor("DJI\x00\x00\x00", "FC350\x00\x00").key == "DJI FC350"
    # zedmap's own table covers drones the database lacks, whatever the make says.
    hb = lookup_sensor("Hasselblad", "L1D-20c")
    assert hb is not None and hb.table == "table" and hb.width_mm == 13.2
    assert lookup_sensor("Foo", "Bar 1") is None and lookup_sensor("Canon", None) is None
    # A real frame whose EXIF repeats the make and pads with NULs.
    p = edited_copy(seneca / "IMG_0537.jpg", tmp_path / "n.jpg", drop=(FP_XRES, FP_UNIT),
                    ifd0={MAKE: "Canon\x00\x00\x00", MODEL: "Canon Canon PowerShot ELPH 300 HS\x00\x00"})
    f = read_frame(p)
    assert f.make == "Canon" and f.model == "Canon Canon PowerShot ELPH 300 HS"
    cam, _ = camera_of(p)
    assert cam.source.startswith("exif-sensor-database") and canon in cam.source


def test_seneca_is_ingested_without_a_camera_file(seneca: Path, tmp_path: Path) -> None:
    log = RunLog(tmp_path / "run_log.jsonl")
    flight = FlightState()
    ingest = Ingest(InputConfig(), flight, log, silent())
    paths = sorted(seneca.glob("*.jpg"))
    ref = ingest.prescan(paths)
    assert ref is not None and ref.size == (3600, 2700) and ref.sizes == {"3600x2700": 36}
    frames = [ingest.read(p) for p in paths]
    log.close()
    assert all(f is not None for f in frames) and not ingest.skipped and len(ingest.frames) == 36
    cam = flight.camera
    assert cam.source.startswith("exif-focal-plane") and cam.guessed and (cam.width, cam.height) == (3600, 2700)
    assert cam.fx == pytest.approx(4.3 / DB_WIDTH_MM * 3600, rel=0.01)
    assert all(f.camera is cam and f.file_size is None for f in frames)
    events = [json.loads(line) for line in (tmp_path / "run_log.jsonl").read_text().splitlines()]
    intr = [e for e in events if e["event"] == "intrinsics"]
    assert len(intr) == 1 and intr[0]["source"] == cam.source and intr[0]["fx"] == pytest.approx(cam.fx)
    assert any(e["event"] == "warning" and "intrinsics guessed from EXIF (exif-focal-plane" in e["message"]
               for e in events)
    assert all(e["camera_source"] == cam.source for e in events if e["event"] == "frame_ingested")


def test_a_frame_without_focal_length_gets_the_default_and_a_loud_warning(toledo: Path, tmp_path: Path) -> None:
    d = tmp_path / "imgs"
    d.mkdir()
    for p in sorted(toledo.glob("*.JPG"))[:3]:
        edited_copy(p, d / p.name, width=None, drop=(FOCAL, FOCAL_35))
    log = RunLog(tmp_path / "log.jsonl")
    flight = FlightState()
    ingest = Ingest(InputConfig(), flight, log, silent())
    assert all(ingest.read(p) is not None for p in sorted(d.glob("*.JPG")))
    log.close()
    assert flight.camera.source.startswith("default-focal-ratio")
    assert flight.camera.fx == pytest.approx(0.85 * 2400)
    warnings = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines() if '"warning"' in x]
    loud = [w for w in warnings if "NO FOCAL LENGTH IN EXIF" in w.get("message", "")]
    assert len(loud) == 1 and "\n" not in loud[0]["message"]
