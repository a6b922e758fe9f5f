"""Mixed image sizes and cameras: resized copies of Toledo frames join the flight in the
reference pixel grid with scaled intrinsics (posed, their poses.json cameras at their own
size), the most common size wins over the first frame's, frames of another camera or
aspect ratio are skipped with a reason, and a marker clicked on a resized copy of a
simulated frame triangulates where the truth says."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from zedmap_plugins.writers.poses import poses_document

from zedmap_gis.config import InputConfig, load_config
from zedmap_gis.flight import FlightState
from zedmap_gis.frames.exif import is_image_file
from zedmap_gis.frames.reference import intrinsics_report, resize_scale
from zedmap_gis.georef.control import control_observations, load_ground_control
from zedmap_gis.model import CameraModel, LocalFrame, Pose, Products
from zedmap_gis.pipeline import Runner
from zedmap_gis.pipeline.ingest import Ingest
from zedmap_gis.plugins import load_registry
from zedmap_gis.progress import silent
from zedmap_gis.runlog import RunLog

RESIZED = ("DJI_0061.JPG", "DJI_0068.JPG", "DJI_0071.JPG")  # the first frame, a member, a middle
SCALE = 0.75


def resized_copy(src: Path, dst: Path, scale: float = SCALE, box: tuple[int, int, int, int] | None = None) -> Path:
    """``src`` resized by ``scale`` (or cropped to ``box``) with its EXIF kept, as an image tool writes it."""
    with Image.open(src) as im:
        exif = im.getexif()
        out = im.crop(box) if box else im.resize((round(im.width * scale), round(im.height * scale)), Image.LANCZOS)
        out.save(dst, exif=exif, quality=92)
    return dst


def mixed_toledo(toledo: Path, seneca_frame: Path | None, dst: Path) -> Path:
    """Toledo's 22 frames with three of them 75 % copies, plus a crop (another aspect ratio)
    of a 23rd copy and a frame of another camera (seneca's Canon), when given."""
    dst.mkdir()
    for p in sorted(toledo.glob("*.JPG")):
        if p.name in RESIZED:
            resized_copy(p, dst / p.name)
        else:
            shutil.copy(p, dst / p.name)
    resized_copy(toledo / "DJI_0075.JPG", dst / "DJI_0075_crop.JPG", box=(0, 0, 2400, 1600))
    if seneca_frame is not None:
        shutil.copy(seneca_frame, dst / "DJI_0076_canon.jpg")
    return dst


def images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if is_image_file(p))


def test_resize_scale() -> None:
    assert resize_scale((1800, 1350), (2400, 1800)) == (0.75, 0.75)
    assert resize_scale((3240, 2430), (3600, 2700)) == (0.9, 0.9)
    assert resize_scale((1333, 1000), (4000, 3000)) is not None  # sides rounded
    assert resize_scale((2400, 1600), (2400, 1800)) is None  # a crop
    assert resize_scale((1800, 2400), (2400, 1800)) is None  # rotated


def test_the_most_common_size_wins_and_odd_frames_are_skipped_with_a_reason(toledo: Path, tmp_path: Path) -> None:
    from conftest import data_dir

    seneca = data_dir("seneca") / "images" / "IMG_0537.jpg"
    folder = mixed_toledo(toledo, seneca, tmp_path / "imgs")
    paths = images_in(folder)
    assert paths[0].name == "DJI_0061.JPG"  # the first frame is a 75 % copy
    log = RunLog(tmp_path / "log.jsonl")
    flight = FlightState()
    ingest = Ingest(InputConfig(), flight, log, silent())
    ref = ingest.prescan(paths)
    assert ref is not None and ref.size == (2400, 1800) and flight.size == (2400, 1800)
    assert ref.sizes == {"2400x1800": 19, "1800x1350": 3, "2400x1600": 1}
    assert ref.cameras == {"DJI FC350": 23, "Canon PowerShot ELPH 300 HS": 1}
    frames = [ingest.read(p) for p in paths]
    log.close()
    used = [f for f in frames if f is not None]
    assert len(used) == 22
    reasons = {Path(s["path"]).name: s["reason"] for s in ingest.skipped}
    assert set(reasons) == {"DJI_0075_crop.JPG", "DJI_0076_canon.jpg"}
    assert "another camera (Canon PowerShot ELPH 300 HS) than the flight's (DJI FC350)" in reasons["DJI_0076_canon.jpg"]
    assert "2400x1600, not a resized copy of the flight's 2400x1800" in reasons["DJI_0075_crop.JPG"]
    assert all("\n" not in r for r in reasons.values())
    # Every used frame works in the 2400 x 1800 grid; the copies keep their own size.
    assert all((f.width, f.height) == (2400, 1800) for f in used)
    copies = {f.name: f for f in used if f.file_size is not None}
    assert set(copies) == set(RESIZED)
    assert all(f.file_size == (1800, 1350) and f.file_scale == (0.75, 0.75) for f in copies.values())
    # The camera comes from a reference-size frame (DJI_0062), not the first (resized) one.
    cam = flight.camera
    assert (cam.width, cam.height) == (2400, 1800) and cam.fx == pytest.approx(3.61 / 6.17 * 2400)
    rep = intrinsics_report({f.index: f for f in used})
    assert rep["frames_by_file_size"] == {"2400x1800": 19, "1800x1350": 3}
    assert rep["resized"] == {n: 0.75 for n in RESIZED}
    # A stream (no scan): the first frame sets the grid, the others join as resized copies.
    stream = Ingest(InputConfig(), FlightState(), RunLog(None), silent())
    got = [stream.read(p) for p in paths]
    assert sum(f is not None for f in got) == 22
    assert stream.reference.size == (1800, 1350) and stream.reference.chosen == "the first frame"
    assert stream.flight.camera.fx == pytest.approx(3.61 / 6.17 * 1800)


@pytest.mark.slow
def test_resized_toledo_frames_are_posed_with_scaled_intrinsics(toledo: Path, tmp_path: Path) -> None:
    folder = mixed_toledo(toledo, None, tmp_path / "imgs")
    paths = images_in(folder)
    reg = load_registry()
    cfg = load_config(reg, None, {"input": {"images": str(folder)}, "matching": {"downsample": 0.25}},
                      stop_after="ba")
    runner = Runner(cfg, reg, tmp_path / "out", stop_after="ba")
    runner.ingest.prescan(paths)  # Runner.run's batch scan
    summary = runner.run(paths)
    assert len(summary.frames) == 22 and [Path(s["path"]).name for s in summary.skipped] == ["DJI_0075_crop.JPG"]
    by_name = {f.name: f for f in summary.frames}
    ids = {by_name[n].index: n for n in RESIZED}
    for w in summary.windows:
        assert not w.fallback and w.stats.converged and w.stats.rmse_final <= 1.0, (w.cluster, w.stats.message)
    georef, stats = runner.georef.final()
    assert stats["status"] == "ok"

    def residual(f: int, pose: Pose) -> np.ndarray:
        return georef.apply_pose(pose).C - runner.frames[f].position

    adjusted = {f: residual(f, p) for w in summary.windows for f, p in w.poses.items() if f not in w.fixed}
    placed = {f: residual(f, p) for w in summary.windows for f, p in w.localized.items()}
    others = [np.abs(r) for f, r in {**adjusted, **placed}.items() if f not in ids]
    worst = np.max(others, axis=0)
    # The copies are posed (in a window or by PnP), as close to their GNSS fixes as the
    # others: keypoints in the wrong pixel grid would put them tens of metres off.
    for f, name in ids.items():
        r = adjusted.get(f, placed.get(f))
        assert r is not None, f"{name} not posed"
        assert np.all(np.abs(r) < worst + 2.0), (name, r, worst)
    mid = next(w for w in summary.windows if by_name["DJI_0071.JPG"].index in w.poses)
    assert len(mid.frame_anchors[by_name["DJI_0071.JPG"].index]) >= 100  # it observes the window's points
    # report.json's intrinsics: the chain's step, the focal length before and after the windows.
    rep = intrinsics_report(runner.frames, summary.windows)
    assert rep["source"].startswith("exif-sensor-database") and rep["guessed"]
    assert rep["fx_initial"] == pytest.approx(3.61 / 6.17 * 2400) and abs(rep["refined_change"]) < 0.05
    assert rep["frames_by_file_size"] == {"2400x1800": 19, "1800x1350": 3}
    # poses.json: the copies' cameras at their own 1800 x 1350 pixels, the focal length 3/4.
    products = Products(frame=runner.local_frame, frames=summary.frames, windows=summary.windows,
                        clusters=summary.clusters)
    from zedmap_gis.products.cameras import local_poses

    products.poses = local_poses(summary.windows, georef)
    doc = {r["name"]: r["camera"] for r in poses_document(products)["frames"]}
    assert set(ids.values()) <= set(doc)
    fx_full = np.median([c["fx"] for n, c in doc.items() if n not in RESIZED])
    for name in RESIZED:
        cam = doc[name]
        assert (cam["width"], cam["height"]) == (1800, 1350)
        assert cam["fx"] == pytest.approx(SCALE * fx_full, rel=0.02)  # windows refine f by < 2 %
        assert cam["cx"] == pytest.approx(899.5) and cam["cy"] == pytest.approx(674.5)
        assert cam["source"].startswith("exif-sensor-database")


def test_a_marker_on_a_resized_copy_triangulates_right(sim_flight, tmp_path: Path) -> None:
    """The simulator's true poses and its GCP list, with one frame a 75 % copy whose marker
    pixels are its own: the control markers triangulate onto their surveyed places as with
    the full-size frame; read in the reference grid instead, they would be metres off."""
    sim = sim_flight
    seen = {}
    for _marker, frame, _, _ in sim.observations:
        seen[frame] = seen.get(frame, 0) + 1
    target = max(seen, key=lambda k: seen[k])  # the frame that sees the most markers
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in sim.images:
        if p.name == target:
            resized_copy(p, folder / p.name)
        else:
            shutil.copy(p, folder / p.name)
    # The GCP list with the copy's observations in its own pixels.
    lines = sim.gcp_list.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        parts = line.split()
        if len(parts) >= 6 and parts[5] == target:
            parts[3] = f"{(float(parts[3]) + 0.5) * SCALE - 0.5:.4f}"
            parts[4] = f"{(float(parts[4]) + 0.5) * SCALE - 0.5:.4f}"
        out.append(" ".join(parts))
    gcp_path = tmp_path / "gcp_list.txt"
    gcp_path.write_text("\n".join(out) + "\n")

    ingest = Ingest(InputConfig(camera=str(sim.camera_json), gnss=str(sim.gnss_csv), crs=sim.crs),
                    FlightState(), RunLog(None), silent())
    paths = images_in(folder)
    ingest.prescan(paths)
    frames = {f.index: f for f in (ingest.read(p) for p in paths) if f is not None}
    assert len(frames) == len(sim.images)
    copy = next(f for f in frames.values() if f.name == target)
    assert copy.file_size == (768, 576) and (copy.width, copy.height) == (1024, 768)
    lf: LocalFrame = ingest.local_frame
    poses = {i: Pose(R=sim.poses[f.name].R, C=lf.to_local(sim.poses[f.name].C[None])[0]) for i, f in frames.items()}
    cameras: dict[int, CameraModel] = {i: sim.camera for i in frames}
    control = load_ground_control(gcp_path)

    on_copy = {o.name for o in control.gcp.observations if o.image == target}
    assert len(on_copy) >= 2
    obs, recs = control_observations(control, poses, cameras, frames, lf)
    err = {o.name: float(np.linalg.norm(o.model - o.world)) for o in obs}
    assert all(recs[k]["status"] == "control" for k in on_copy), recs
    assert max(err[k] for k in on_copy) < 0.02, err
    # The same observations read as reference-grid pixels (no scaling): metres off, or rejected.
    copy.file_size = None
    obs, recs = control_observations(control, poses, cameras, frames, lf)
    bad = [r for k, r in recs.items() if k in on_copy and (r["status"] != "control" or r["reprojection_px"] > 2.0)]
    assert bad, recs
    copy.file_size = (768, 576)
    # poses.json writes the copy's camera at 768 x 576, so evaluate's markers agree too.
    from zedmap_gis.georef.markers import triangulate_markers
    from zedmap_gis.metrics.markers import pose_set_from_document

    products = Products(frame=lf, frames=[frames[i] for i in sorted(frames)], poses=poses)
    doc = poses_document(products)
    cam = next(r["camera"] for r in doc["frames"] if r["name"] == target)
    assert (cam["width"], cam["height"]) == (768, 576) and cam["fx"] == pytest.approx(SCALE * sim.camera.fx, rel=1e-3)
    tri = triangulate_markers(control.gcp, pose_set_from_document(json.loads(json.dumps(doc))))
    for k in on_copy:
        assert tri[k]["status"] == "measured" and target in tri[k]["images"]
        assert np.linalg.norm(tri[k]["error"]) < 0.02 and tri[k]["reprojection_px"] < 0.5, tri[k]
