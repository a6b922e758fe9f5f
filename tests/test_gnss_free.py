"""Flights without GNSS whose pose chain breaks: segments, each georeferenced by its own control.

``bundle.anchor_frames = 0`` forces the weak link: no window may hold an earlier
one's frames fixed, so every window starts from two views, and without GNSS
nothing ties it to the one before (a new segment in a model frame of its own).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.cli import main
from zedmap_gis.io import read_raster
from zedmap_gis.metrics import compare_dsm


def _centre_errors(out: Path, sim) -> np.ndarray:
    poses = json.loads((out / "poses.json").read_text())
    posed = [f for f in poses["frames"] if f.get("status") in ("window", "anchor", "localized")]
    return np.array([np.array(f["C"]) - sim.poses[f["name"]].C for f in posed]).reshape(-1, 3)


def _run(sim, out: Path, gcp: Path) -> dict:
    rc = main(["run", str(sim.images_dir), "-o", str(out), "--progress", "none", "-q", "--no-gnss",
               "--camera", str(sim.camera_json), "--gcp", str(gcp), "--width", "640",
               "--set", "bundle.anchor_frames=0"])
    assert rc == 0
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def segmented(sim_flight, tmp_path_factory):
    out = tmp_path_factory.mktemp("segments") / "out"
    return out, _run(sim_flight, out, sim_flight.gcp_list)


def test_every_segment_is_georeferenced_by_its_own_control_points(segmented, sim_flight) -> None:
    out, report = segmented
    segments = report["run"]["segments"]
    assert len(segments) >= 3  # every window started a segment of its own
    assert all(s["georeferenced"] and s["control"]["used"] >= 3 for s in segments), segments
    log = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "segment_started" for e in log) == len(segments) - 1
    # Every camera lands on the truth, whichever segment it was solved in.
    err = _centre_errors(out, sim_flight)
    assert len(err) >= 12
    assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.10, err
    # The segments' depth maps were moved with them: the DSM lies on the true DSM as it is.
    res = compare_dsm(read_raster(out / "dsm.tif"), read_raster(sim_flight.dsm), align="none")
    assert res["n_both_in_area"] > 10000
    assert res["raw"]["nmad"] < 0.2 and abs(res["raw"]["median"]) < 0.1, res["raw"]


def test_a_segment_without_enough_control_is_left_out(segmented, sim_flight, tmp_path: Path) -> None:
    """Keep in the GCP list only markers that the first segment sees: the others see fewer than
    three and are left out of the products, reported, and the first is still on the truth."""
    _, report = segmented
    first = report["run"]["segments"][0]
    keep = set(first["control"]["residuals"])
    others = [set(s["control"]["residuals"]) for s in report["run"]["segments"][1:]]
    assert any(len(o & keep) < 3 for o in others)  # the test is only meaningful if so
    lines = sim_flight.gcp_list.read_text().splitlines()
    text = [lines[0]] + [ln for ln in lines[1:] if ln.split() and ln.split()[-1] in keep]
    gcp = tmp_path / "gcp_first_segment.txt"
    gcp.write_text("\n".join(text) + "\n")
    out = tmp_path / "out"
    report = _run(sim_flight, out, gcp)
    segments = report["run"]["segments"]
    left = [s for s in segments if not s["georeferenced"]]
    assert left and all("control point" in s["reason"] for s in left)
    assert segments[0]["georeferenced"]
    log = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "segment_left_out" for e in log) == len(left)
    err = _centre_errors(out, sim_flight)
    assert 3 <= len(err) < 16 and np.abs(err).max() < 0.15
    res = compare_dsm(read_raster(out / "dsm.tif"), read_raster(sim_flight.dsm), align="none")
    assert res["raw"]["nmad"] < 0.2 and abs(res["raw"]["median"]) < 0.1, res["raw"]


def test_without_control_only_the_largest_segment_is_kept(sim_flight, tmp_path: Path) -> None:
    out = tmp_path / "out"
    rc = main(["run", str(sim_flight.images_dir), "-o", str(out), "--progress", "none", "-q", "--no-gnss",
               "--camera", str(sim_flight.camera_json), "--width", "640", "--set", "bundle.anchor_frames=0"])
    assert rc == 0
    segments = json.loads((out / "report.json").read_text())["run"]["segments"]
    kept = [s for s in segments if not s["reason"]]
    assert len(kept) == 1 and kept[0]["frames"] == max(s["frames"] for s in segments)
    assert not any(s["georeferenced"] for s in segments)
    poses = json.loads((out / "poses.json").read_text())
    assert not poses["georeferenced"]
    assert read_raster(out / "dsm.tif").data.size > 0
