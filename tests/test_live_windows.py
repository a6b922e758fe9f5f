"""Live windows (``zedmap run/watch --live``, ``clustering.live``) on the simulated flight.

Every frame after a first pair is a cluster of its own: bundle-adjusted
with the previous windows' last frames held fixed, then given a depth map
against the two nearest of them and fused, as soon as it arrives. The
cameras must stay as accurate as with the paper's clustering (no drift from
solving one frame at a time), and the map must cover more of the flight.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.commands.demo import pose_accuracy
from zedmap_gis.config import load_config
from zedmap_gis.io.cog import read_raster
from zedmap_gis.metrics import compare_dsm
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry


def _run(sim, out, clustering: dict, depth: dict | None = None):
    reg = load_registry()
    over = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv), "camera": str(sim.camera_json)},
            "clustering": clustering, "depth": depth or {}}
    runner = Runner(load_config(reg, None, over), reg, out)
    return runner, runner.run(sorted(sim.images))


@pytest.fixture(scope="module")
def live_and_default(sim_flight, tmp_path_factory):
    return {
        "live": _run(sim_flight, tmp_path_factory.mktemp("live"), {"live": True}),
        # The paper's clusters and one depth map per cluster.
        "default": _run(sim_flight, tmp_path_factory.mktemp("default"), {}, {"frames": "middle"}),
    }


def test_every_frame_is_adjusted_and_mapped_in_its_own_window(live_and_default, sim_flight) -> None:
    runner, summary = live_and_default["live"]
    n = len(sim_flight.images)
    assert [c.frames for c in summary.clusters] == [[0, 1]] + [[i] for i in range(2, n)]
    assert not any(w.fallback for w in summary.windows)
    # Each single frame was solved against fixed pose anchors from the windows before it.
    assert all(len(w.fixed) >= 2 for w in summary.windows[1:])
    # One depth map per window, of its own frame, and every one of them fused.
    records = [json.loads(line) for line in (runner.out_dir / "run_log.jsonl").read_text().splitlines()]
    depth_frames = sorted(r["frame"] for r in records if r["event"] == "depth_done")
    assert depth_frames == list(range(1, n))


def test_live_cameras_are_as_accurate_and_the_map_covers_more(live_and_default, sim_flight) -> None:
    truth = {name: pose.C for name, pose in sim_flight.poses.items()}
    acc = {k: pose_accuracy(r, truth) for k, (r, _) in live_and_default.items()}
    assert acc["live"]["frames"] == len(sim_flight.images)
    # Measured: 1.02 cm live against 1.14 cm with the paper's clusters (after a similarity);
    # the DSM has 14 % more cells, at the same NMAD against the truth (0.096 m against 0.095).
    assert acc["live"]["relative_rmse_m"] < 0.03
    assert acc["live"]["relative_rmse_m"] < 1.5 * acc["default"]["relative_rmse_m"] + 0.005
    truth_dsm = read_raster(sim_flight.dsm)
    res = {k: compare_dsm(read_raster(r.out_dir / "dsm.tif"), truth_dsm, align="xyz")
           for k, (r, _) in live_and_default.items()}
    cells = {k: v["n_compared"] for k, v in res.items()}
    assert cells["live"] > 1.08 * cells["default"]
    assert res["live"]["aligned"]["nmad"] < 0.15


def test_live_flag_sets_single_frame_clusters(tmp_path, sim_flight) -> None:
    out = tmp_path / "clusters_only"
    cmd = [sys.executable, "-m", "zedmap_gis.cli", "run", str(sim_flight.images_dir), "-o", str(out),
           "--gnss", str(sim_flight.gnss_csv), "--camera", str(sim_flight.camera_json),
           "--live", "--stop-after", "clusters", "--progress", "none", "-q"]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    used = json.loads((out / "used_config.json").read_text())
    assert used["clustering"]["live"] is True
    footprints = json.loads((out / "clusters.geojson").read_text())["features"]
    cluster_of = [f["properties"]["cluster"] for f in sorted(footprints, key=lambda f: f["properties"]["index"])]
    assert cluster_of == [0, *range(len(sim_flight.images) - 1)]


TOLEDO = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "toledo" / "images"


@pytest.mark.skipif(not TOLEDO.is_dir(), reason="needs ../shared/data/toledo")
def test_live_windows_on_toledo_leave_no_deep_outliers(tmp_path) -> None:
    # Both stereo partners of a live frame lie behind it. Depths only one of them sees,
    # unconfirmed by an anchor, once put 3 568 of the DSM's 388 764 cells (0.9 %) more than
    # 10 m below its 10th percentile, some 70 m below; with DepthRequest.min_views 2 none.
    reg = load_registry()
    over = {"input": {"images": str(TOLEDO)}, "clustering": {"live": True}}
    summary = Runner(load_config(reg, None, over), reg, tmp_path).run(sorted(TOLEDO.iterdir()))
    assert len(summary.clusters) >= 20
    dsm = read_raster(tmp_path / "dsm.tif", band=1)
    z = dsm.data[np.isfinite(dsm.data) & (dsm.data != dsm.nodata)]
    ground = float(np.percentile(z, 10))
    assert z.size > 300_000
    assert (z < ground - 10.0).mean() < 0.001, (ground, int((z < ground - 10.0).sum()), z.size)


def test_watch_live_sheds_waiting_depth_maps_and_run_live_does_not(tmp_path, sim_flight) -> None:
    import argparse

    from zedmap_gis.commands._pipeline_args import add_pipeline_args, config_from_args

    p = argparse.ArgumentParser()
    add_pipeline_args(p)
    args = p.parse_args([str(sim_flight.images_dir), "-o", str(tmp_path), "--live"])
    reg = load_registry()
    # A batch run feeds frames as fast as it can read them: skipping would drop most maps.
    assert config_from_args(args, reg, source="folder").depth.max_waiting == 0
    assert config_from_args(args, reg, source="watch").depth.max_waiting == 1
    args = p.parse_args([str(sim_flight.images_dir), "-o", str(tmp_path)])
    assert config_from_args(args, reg, source="watch").depth.max_waiting == 0


def test_shedding_skips_the_oldest_waiting_maps_never_the_newest_or_a_running_one() -> None:
    from concurrent.futures import Future

    from zedmap_gis.config import DepthConfig
    from zedmap_gis.model import Cluster
    from zedmap_gis.pipeline.scheduler import DepthModelRef, DepthScheduler

    def scheduler_with(limit: int, states: list[str], arrived: float | None = 10.0):
        # Cluster i's frame arrived at time i, the newest one's at ``arrived``.
        futures = []
        for i, state in enumerate(states):
            fut: Future = Future()
            if state == "running":
                assert fut.set_running_or_notify_cancel()
            elif state == "done":
                fut.set_result({"cluster": i})
            futures.append((Cluster(id=i, frames=[i], window=[i], middle=i), fut))
        logged = []
        scheduler = DepthScheduler(None, DepthModelRef("stereo", None), DepthConfig(max_waiting=limit), {}, None,
                                Path("."), log=lambda event, **f: logged.append((event, f)))
        scheduler.pending = list(futures)
        scheduler.counts.submitted = len(states)
        if arrived is not None:
            scheduler.arrived = {**{i: float(i) for i in range(len(states) - 1)}, len(states) - 1: arrived}
        scheduler.shed(futures[-1][0])
        return scheduler, futures, logged

    # One running, three waiting (the newest last): with room for one, the two older ones go.
    scheduler, futures, logged = scheduler_with(1, ["done", "running", "waiting", "waiting", "waiting"])
    assert [c.id for c, _ in scheduler.pending] == [0, 1, 4]
    assert futures[2][1].cancelled() and futures[3][1].cancelled()
    assert not futures[1][1].cancelled() and not futures[4][1].cancelled()
    assert [r["cluster"] for r in scheduler.skipped] == [2, 3]
    assert all(r["superseded_by"] == 4 for r in scheduler.skipped)
    assert [e for e, _ in logged] == ["depth_skipped", "depth_skipped"]
    assert scheduler.counts.submitted == 3
    # Room for two: only the oldest waiting one goes; 0 turns shedding off.
    scheduler, _, _ = scheduler_with(2, ["running", "waiting", "waiting", "waiting"])
    assert [c.id for c, _ in scheduler.pending] == [0, 2, 3]
    scheduler, _, logged = scheduler_with(0, ["running", "waiting", "waiting", "waiting"])
    assert len(scheduler.pending) == 4 and not logged
    # Not behind a live stream: the newest frame was there as early as the waiting ones
    # (a folder full before the watch began), or its arrival is unknown (a batch run).
    scheduler, _, logged = scheduler_with(1, ["running", "waiting", "waiting", "waiting"], arrived=1.5)
    assert [c.id for c, _ in scheduler.pending] == [0, 2, 3] and len(logged) == 1  # only frame 1 came before
    scheduler, _, logged = scheduler_with(1, ["running", "waiting", "waiting", "waiting"], arrived=1.0)
    assert len(scheduler.pending) == 4 and not logged
    scheduler, _, logged = scheduler_with(1, ["running", "waiting", "waiting", "waiting"], arrived=None)
    assert len(scheduler.pending) == 4 and not logged
