"""``zedmap watch``: frames processed as they are written, half-written files not read early."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from datetime import datetime, timedelta
from pathlib import Path

import pytest
from synthetic_images import write_jpeg

ZEDMAP = str(Path(sys.executable).with_name("zedmap"))


def test_watch_processes_frames_as_they_arrive(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    t0 = datetime(2024, 5, 1, 12)
    for i in range(7):
        # A straight strip northwards, 15 m apart: 60 m above ground.
        write_jpeg(src / f"IMG_{i:03d}.jpg", size=(320, 240), lat=47.07 + i * 15 / 111_200,
                   time=t0 + timedelta(seconds=2 * i), seed=i)
    live = tmp_path / "incoming"
    live.mkdir()
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [ZEDMAP, "watch", str(live), "-o", str(out), "--stop-after", "clusters", "--flight-height", "60",
         "--idle-timeout", "4", "--poll", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        for i in range(7):
            data = (src / f"IMG_{i:03d}.jpg").read_bytes()
            target = live / f"IMG_{i:03d}.jpg"
            if i == 3:
                # A slow copy: half the file, a pause longer than the settle time, the rest.
                with open(target, "wb") as fh:
                    fh.write(data[: len(data) // 2])
                    fh.flush()
                    time.sleep(2.0)
                    fh.write(data[len(data) // 2:])
            else:
                target.write_bytes(data)
            time.sleep(0.3)
        # A copy that never finishes.
        (live / "IMG_999.jpg").write_bytes(data[: len(data) // 3])
        _stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["frames_used"] == 7  # the slow copy was read once complete
    assert not summary["frames_skipped"]
    assert sum(len(c["frames"]) for c in summary["clusters"]) == 7
    assert "IMG_999.jpg" in stderr and "never finished writing" in stderr
    events = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    ingested = [e["name"] for e in events if e["event"] == "frame_ingested"]
    assert ingested == [f"IMG_{i:03d}.jpg" for i in range(7)]  # arrival order
    closed = [e for e in events if e["event"] == "cluster_closed"]
    assert closed and closed[0]["t"] < events[-1]["t"]
    assert (out / "clusters.geojson").exists()


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_watch_finalizes_on_interrupt(tmp_path: Path, signame: str) -> None:
    """Ctrl-C, or SIGTERM (``kill``), ends the watch with the products of the frames so far."""
    import signal

    live = tmp_path / "incoming"
    live.mkdir()
    t0 = datetime(2024, 5, 1, 12)
    for i in range(4):
        write_jpeg(live / f"IMG_{i:03d}.jpg", size=(320, 240), lat=47.07 + i * 15 / 111_200,
                   time=t0 + timedelta(seconds=2 * i), seed=i)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [ZEDMAP, "watch", str(live), "-o", str(out), "--stop-after", "clusters", "--flight-height", "60",
         "--idle-timeout", "0", "--poll", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # A test run started in the background (``pytest &``) ignores SIGINT, and a child
        # inherits that: give it the default, as an interactive terminal would.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    log = out / "run_log.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if log.exists() and log.read_text().count('"frame_ingested"') == 4:
            break
        time.sleep(0.2)
    proc.send_signal(getattr(signal, signame))
    try:
        _stdout, stderr = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:  # say where it hangs before failing
        status = Path(f"/proc/{proc.pid}/status").read_text()
        dump = subprocess.run([str(Path(sys.executable).with_name("py-spy")), "dump", "--pid", str(proc.pid)],
                              capture_output=True, text=True)
        proc.kill()
        proc.communicate()
        pytest.fail(f"watch did not finish after {signame}\n{status}\n{dump.stdout}\n{dump.stderr}")
    assert proc.returncode == 0, stderr
    assert "interrupted" in stderr
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["frames_used"] == 4 and len(summary["clusters"]) >= 1
