"""``zedmap watch``: frames processed as they are written, half-written files not read early."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from synthetic_images import write_jpeg

ZEDMAP = str(Path(sys.executable).with_name("zedmap"))


def _strip(folder: Path, n: int) -> None:
    """``n`` frames of a straight strip northwards, 15 m apart, 2 s apart, in ``folder``."""
    folder.mkdir()
    t0 = datetime(2024, 5, 1, 12)
    for i in range(n):
        write_jpeg(folder / f"IMG_{i:03d}.jpg", size=(320, 240), lat=47.07 + i * 15 / 111_200,
                   time=t0 + timedelta(seconds=2 * i), seed=i)


def _watch(live: Path, out: Path, *extra: str, **popen: Any) -> subprocess.Popen:
    """``zedmap watch`` of ``live`` up to the clusters (60 m above ground), in the background."""
    return subprocess.Popen(
        [ZEDMAP, "watch", str(live), "-o", str(out), "--stop-after", "clusters", "--flight-height", "60", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen,
    )


def test_watch_processes_frames_as_they_arrive(tmp_path: Path) -> None:
    src = tmp_path / "src"
    _strip(src, 7)
    live = tmp_path / "incoming"
    live.mkdir()
    out = tmp_path / "out"
    proc = _watch(live, out, "--idle-timeout", "4", "--poll", "0.2")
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
    _strip(live, 4)
    out = tmp_path / "out"
    proc = _watch(
        live, out, "--idle-timeout", "0", "--poll", "0.2",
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


def test_watch_source_announces_a_pause_once_nothing_is_written(tmp_path: Path) -> None:
    """PAUSE comes once no frame has come, and no file been written to, for the pause time;
    never while a slow copy is still growing, and a stale half-written file does not block it."""
    import threading

    from plugins.sources.watch import WatchParams, WatchSource
    from zedmap_gis.stages import PAUSE

    src = tmp_path / "src"
    src.mkdir()
    for i in range(7):
        write_jpeg(src / f"IMG_{i:03d}.jpg", size=(64, 48), seed=i)
    live = tmp_path / "incoming"
    live.mkdir()
    params = WatchParams(poll_seconds=0.05, settle_seconds=0.1, idle_timeout=3.0,
                         pause_intervals=3.0, pause_min_seconds=0.8)
    source = WatchSource(params)
    marks: dict[str, float] = {}

    def copy(i: int) -> None:
        (live / f"IMG_{i:03d}.jpg").write_bytes((src / f"IMG_{i:03d}.jpg").read_bytes())

    def writer() -> None:
        for i in range(4):
            copy(i)
            time.sleep(0.15)
        # A slow copy, growing for 1.5 s: longer than the pause time, but not a pause.
        data = (src / "IMG_004.jpg").read_bytes()
        with open(live / "IMG_004.jpg", "wb") as fh:
            for k in range(5):
                fh.write(data[k * len(data) // 6:(k + 1) * len(data) // 6])
                fh.flush()
                time.sleep(0.3)
            fh.write(data[5 * len(data) // 6:])
        marks["slow_done"] = time.monotonic()
        time.sleep(1.6)  # the drone has landed
        copy(5)
        time.sleep(0.15)
        copy(6)
        (live / "IMG_999.jpg").write_bytes(data[: len(data) // 3])  # a copy that never finishes
        marks["last"] = time.monotonic()

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    items, when = [], []
    for item in source.paths(live):
        items.append(item if item is PAUSE else item.name)
        when.append(time.monotonic())
    thread.join()
    names = [f"IMG_{i:03d}.jpg" for i in range(7)]
    assert items == [*names[:5], PAUSE, *names[5:], PAUSE]
    first, second = (t for it, t in zip(items, when, strict=True) if it is PAUSE)
    assert first - marks["slow_done"] >= 0.8  # the pause time after the slow copy's end
    assert first < marks["last"]
    assert second - marks["last"] >= 0.8
    assert second - marks["last"] < 3.0  # before the idle timeout, despite IMG_999
    assert source.pause_after([0.0, 2.0, 4.0, 6.5]) == 6.0  # 3 x the median interval
    assert WatchSource(WatchParams(pause_intervals=0)).pause_after([0.0, 2.0]) is None


def test_watch_maps_the_open_cluster_when_the_stream_pauses(tmp_path: Path) -> None:
    """The frames before a pause are clustered at the pause, not at the idle timeout; frames
    after it go on in a new cluster."""
    src = tmp_path / "src"
    _strip(src, 10)
    live = tmp_path / "incoming"
    live.mkdir()
    out = tmp_path / "out"
    proc = _watch(live, out, "--idle-timeout", "5", "--poll", "0.1", "--pause-intervals", "3", "--progress", "json",
                  "--set", "frame_source.pause_min_seconds=1.5", "--set", "frame_source.settle_seconds=0.2")
    try:
        for i in range(10):
            (live / f"IMG_{i:03d}.jpg").write_bytes((src / f"IMG_{i:03d}.jpg").read_bytes())
            time.sleep(4.0 if i == 6 else 0.3)
        _stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    events = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    ingested = {e["index"]: e["t"] for e in events if e["event"] == "frame_ingested"}
    closed = [e for e in events if e["event"] == "cluster_closed"]
    paused = [e for e in events if e["event"] == "stream_paused"]
    assert len(paused) == 2  # after frame 6 and after frame 9
    at_pause = [c for c in closed if c["reason"].endswith("pause")]
    assert at_pause and at_pause[0]["frames"][-1] == 6
    # Closed within the pause time (+ polling) of the last frame, long before the frame after it.
    assert 1.5 <= at_pause[0]["t"] - ingested[6] < 3.5
    assert at_pause[0]["t"] < ingested[7]
    assert sorted(i for c in closed for i in c["frames"]) == list(range(10))
    assert all(min(c["frames"]) > 6 for c in closed if c["t"] > ingested[7])
    # The user is told (a JSON status line here; a line above the bars on a terminal).
    said = [json.loads(line)["message"] for line in stderr.splitlines() if line.startswith("{")]
    assert sum("no new frame for a while" in m for m in said) == 2
