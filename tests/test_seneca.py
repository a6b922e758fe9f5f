"""seneca (../shared/data): a fixed-wing flight of a compact NIR camera, run with no camera file and defaults.

Its EXIF has a focal length in mm and the sensor's pixel density but no 35 mm
equivalent; the frames tilt and bank (no gimbal) and the fields have little
texture. The run must ingest every frame, keep the windows it can solve, report
the ones it cannot, and make a DSM without heights tens of metres off.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import data_dir

from zedmap_gis.io.cog import read_raster
from zedmap_gis.metrics.heights import heights_of

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def seneca_run(tmp_path_factory) -> Path:
    images = data_dir("seneca") / "images"
    out = tmp_path_factory.mktemp("seneca") / "out"
    proc = subprocess.run([sys.executable, "-m", "zedmap_gis.cli", "run", str(images), "-o", str(out),
                           "--progress", "none"], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_every_frame_is_used_with_intrinsics_from_exif(seneca_run: Path) -> None:
    summary = json.loads((seneca_run / "run_summary.json").read_text())
    assert summary["frames_used"] == 36 and summary["frames_skipped"] == []
    poses = json.loads((seneca_run / "poses.json").read_text())
    sources = {json.dumps(r["camera"].get("source")) for r in poses["frames"]}
    assert any("focal-plane" in s for s in sources)


def test_most_frames_are_bundle_adjusted_and_failures_are_reported(seneca_run: Path) -> None:
    poses = json.loads((seneca_run / "poses.json").read_text())
    status = [r.get("status") for r in poses["frames"]]
    assert sum(s in ("window", "anchor", "localized") for s in status) >= 26  # measured: 28 of 36
    summary = json.loads((seneca_run / "run_summary.json").read_text())
    failed = [w for w in summary["windows"] if w.get("fallback")]
    assert len(failed) <= 3
    reasons = {r["cluster"]: r["reason"] for r in summary["depth_not_made"] if "frame" not in r}
    assert all(w["cluster"] in reasons for w in failed)


def test_the_dsm_has_no_heights_tens_of_metres_off_and_covers_most_of_the_seen_ground(seneca_run: Path) -> None:
    z, valid = heights_of(read_raster(seneca_run / "dsm.tif"))
    h = z[valid]
    far = np.mean(np.abs(h - np.median(h)) > 30.0)
    assert far <= 0.001  # the flight's farmland varies by a few metres
    cov = json.loads((seneca_run / "report.json").read_text())["coverage"]
    assert cov["fraction"] >= 0.65
