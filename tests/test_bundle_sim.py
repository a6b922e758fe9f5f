"""Window bundle adjustment on a simulated flight: accuracy against the true poses and depth.

Measured with GNSS noise of 2 m (horizontal) and 3 m (vertical), one sigma.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.config import load_config
from zedmap_gis.geometry import similarity_transform
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry


@pytest.fixture(scope="module")
def ba_run(sim_flight, tmp_path_factory):
    reg = load_registry()
    sim = sim_flight
    over = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv),
                      "camera": str(sim.camera_json)}}
    cfg = load_config(reg, None, over, stop_after="ba")
    out = tmp_path_factory.mktemp("ba_run")
    runner = Runner(cfg, reg, out, stop_after="ba")
    summary = runner.run(sorted(sim.images))
    georef, stats = runner.georef.final()
    est, tru, win = [], [], []
    for w in summary.windows:
        assert not w.fallback, w.stats.message
        for f, pose in {**w.poses, **w.localized}.items():
            if f in w.fixed:
                continue
            name = runner.frames[f].name
            est.append(runner.local_frame.to_crs(georef.apply_pose(pose).C[None])[0])
            tru.append(sim.poses[name].C)
            win.append(w.cluster)
    return {"runner": runner, "summary": summary, "georef": georef, "stats": stats, "out": out,
            "est": np.array(est), "tru": np.array(tru), "win": np.array(win)}


def test_every_window_converges_below_half_a_pixel(ba_run) -> None:
    windows = ba_run["summary"].windows
    assert len(windows) >= 4
    for w in windows:
        assert w.stats.converged and w.stats.status == "ok"
        assert w.stats.rmse_final <= 0.5, (w.cluster, w.stats.rmse_final)
        assert w.stats.rmse_final < w.stats.rmse_initial
        assert w.stats.iterations > 0 and w.stats.seconds > 0
    # Windows after the first are anchored on earlier frames and tie-points.
    assert all(w.fixed for w in windows[1:])
    log = [json.loads(line) for line in (ba_run["out"] / "run_log.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "window_done" for e in log) == len(windows)


def test_relative_accuracy_and_no_drift(ba_run) -> None:
    est, tru, win = ba_run["est"], ba_run["tru"], ba_run["win"]
    s, R, t = similarity_transform(est, tru)
    err = np.linalg.norm(s * est @ R.T + t - tru, axis=1)
    height = 60.0
    rmse = float(np.sqrt(np.mean(err**2)))
    assert rmse <= 0.001 * height, f"centre RMSE {rmse:.3f} m after similarity alignment"
    first, last = win.min(), win.max()
    e_first = np.sqrt(np.mean(err[win == first] ** 2))
    e_last = np.sqrt(np.mean(err[win == last] ** 2))
    assert e_last <= max(e_first, 0.0005 * height), (e_first, e_last)


def test_absolute_accuracy_within_gnss_noise(ba_run) -> None:
    est, tru = ba_run["est"], ba_run["tru"]
    d = est - tru
    d -= d.mean(axis=0)  # translation-only alignment
    horiz = float(np.sqrt(np.mean((d[:, :2] ** 2).sum(1))))
    vert = float(np.sqrt(np.mean(d[:, 2] ** 2)))
    assert horiz <= 2.0 and vert <= 3.0, (horiz, vert)


def test_anchor_depth_against_true_depth(ba_run, sim_flight) -> None:
    runner, georef = ba_run["runner"], ba_run["georef"]
    est, tru = ba_run["est"], ba_run["tru"]
    scale_err = similarity_transform(est, tru)[0]  # residual global scale left by GNSS noise
    files = sorted(Path(ba_run["out"], "work").glob("anchors_*.npz"))
    assert len(files) == len(ba_run["summary"].windows)
    for path in files:
        z = np.load(path)
        name = runner.frames[int(z["frame"])].name
        truth = np.load(sim_flight.depth[name])
        h, w = truth.shape
        uv = z["uv"]
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
        true_d = truth[v, u]
        ok = np.isfinite(true_d)
        depth = z["depth"] * georef.s
        rel_abs = np.abs(depth[ok] - true_d[ok]) / true_d[ok]
        rel_scaled = np.abs(depth[ok] * scale_err - true_d[ok]) / true_d[ok]
        # Metric depth as georeferenced from GNSS: the global scale is as good as 12 noisy
        # fixes allow (about 1 %); the shape of the depth (scale removed) is much better.
        assert np.median(rel_abs) <= 0.015, np.median(rel_abs)
        assert np.median(rel_scaled) <= 0.005, np.median(rel_scaled)
        q = [((uv[:, 0] < w / 2) & (uv[:, 1] < h / 2)).sum(), ((uv[:, 0] >= w / 2) & (uv[:, 1] < h / 2)).sum(),
             ((uv[:, 0] < w / 2) & (uv[:, 1] >= h / 2)).sum(), ((uv[:, 0] >= w / 2) & (uv[:, 1] >= h / 2)).sum()]
        assert min(q) >= 10, (path.name, q)
        assert np.all(z["sigma"] > 0) and np.median(z["sigma"] / z["depth"]) < 0.01


def test_anchor_depth_metric_and_no_drift_on_a_four_strip_flight(tmp_path_factory) -> None:
    """On a 40-frame, 4-strip flight the GNSS-derived scale is good enough for metric anchors
    within 0.5 % of the true depth (the 16-frame flight above is limited to about 1 %), and
    the pose chain does not drift over its 9 clusters and three strip changes. (With the
    carried tie-points held fixed in anchored windows, this flight's last cluster was 7.9 cm
    off against 3.6 cm for the first.)"""
    from zedmap_gis.simulate import SimParams, simulate

    sim = simulate(tmp_path_factory.mktemp("sim40"), SimParams(frames=40, strips=4, width=1024, height=768, seed=3))
    reg = load_registry()
    cfg = load_config(reg, None, {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv),
                                            "camera": str(sim.camera_json)}}, stop_after="ba")
    out = tmp_path_factory.mktemp("ba40")
    runner = Runner(cfg, reg, out, stop_after="ba")
    summary = runner.run(sorted(sim.images))
    georef, _ = runner.georef.final()
    est, tru, win = [], [], []
    for w in summary.windows:
        assert not w.fallback and w.stats.rmse_final <= 0.5
        for f, pose in {**w.poses, **w.localized}.items():
            if f not in w.fixed:
                est.append(runner.local_frame.to_crs(georef.apply_pose(pose).C[None])[0])
                tru.append(sim.poses[runner.frames[f].name].C)
                win.append(w.cluster)
    est, tru, win = np.array(est), np.array(tru), np.array(win)
    s, R, t = similarity_transform(est, tru)
    err = np.linalg.norm(s * est @ R.T + t - tru, axis=1)
    assert np.sqrt(np.mean(err**2)) <= 0.001 * 60.0
    assert len(set(win)) >= 8
    e_first = np.sqrt(np.mean(err[win == win.min()] ** 2))
    e_last = np.sqrt(np.mean(err[win == win.max()] ** 2))
    assert e_last <= max(e_first, 0.0005 * 60.0), (e_first, e_last)
    for path in sorted(Path(out, "work").glob("anchors_*.npz")):
        z = np.load(path)
        truth = np.load(sim.depth[runner.frames[int(z["frame"])].name])
        h, w_ = truth.shape
        u = np.clip(np.round(z["uv"][:, 0]).astype(int), 0, w_ - 1)
        v = np.clip(np.round(z["uv"][:, 1]).astype(int), 0, h - 1)
        true_d = truth[v, u]
        ok = np.isfinite(true_d)
        rel = np.abs(z["depth"][ok] * georef.s - true_d[ok]) / true_d[ok]
        assert np.median(rel) <= 0.005, (path.name, np.median(rel))


def _centre_rmse(runner: Runner, windows, sim) -> float:
    georef, _ = runner.georef.final()
    est, tru = [], []
    for w in windows:
        for f, pose in {**w.localized, **w.poses}.items():
            est.append(runner.local_frame.to_crs(georef.apply_pose(pose).C[None])[0])
            tru.append(sim.poses[runner.frames[f].name].C)
    est, tru = np.array(est), np.array(tru)
    s, R, t = similarity_transform(est, tru)
    return float(np.sqrt(np.mean(np.sum((s * est @ R.T + t - tru) ** 2, axis=1))))


def test_final_adjustment_keeps_the_accuracy_and_refuses_the_depth_maps(ba_run, sim_flight, tmp_path) -> None:
    """``bundle.final_adjustment``: one BA over every window's tie-points after the
    stream; the cameras stay as accurate as the windows' (against the truth, after a
    similarity), the saved depth maps move to the refined poses, the products are fused
    again from them, and the report says what was done."""
    from zedmap_gis.depth import load_depth

    reg = load_registry()
    sim = sim_flight
    over = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv), "camera": str(sim.camera_json)},
            "bundle": {"final_adjustment": True}}
    cfg = load_config(reg, None, over, stop_after="all")
    out = tmp_path / "out"
    runner = Runner(cfg, reg, out, stop_after="all")
    summary = runner.run(sorted(sim.images))
    log = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    final = [e for e in log if e["event"] == "final_adjustment"]
    assert len(final) == 1 and final[0]["status"] == "ok", final
    assert final[0]["rmse_final_px"] < final[0]["rmse_initial_px"]
    assert final[0]["frames"] == len({f for w in summary.windows for f in w.poses})
    before = _centre_rmse(ba_run["runner"], ba_run["summary"].windows, sim)
    after = _centre_rmse(runner, summary.windows, sim)
    assert after <= max(1.25 * before, 0.01) and after <= 0.001 * 60.0, (before, after)
    # The depth maps were moved to the refined poses before they were fused again.
    by_cluster = {w.cluster: w for w in summary.windows}
    unadjusted = {f: p for w in ba_run["summary"].windows for f, p in {**w.localized, **w.poses}.items()}
    moved = []
    assert summary.depth_maps
    for rec in summary.depth_maps:
        w = by_cluster[rec["cluster"]]
        pose = w.poses.get(rec["frame"], w.localized.get(rec["frame"]))
        dm = load_depth(Path(rec["path"]))
        assert np.allclose(dm.pose.C, pose.C) and np.allclose(dm.pose.R, pose.R)
        moved.append(float(np.linalg.norm(dm.pose.C - unadjusted[rec["frame"]].C)))
    assert max(moved) > 1e-4, moved  # the same windows as ba_run's, then moved by the adjustment
    report = json.loads((out / "report.json").read_text())
    assert report["bundle_adjustment"]["final"]["status"] == "applied"
    assert report["timings"]["refusion"]["calls"] == 1
    assert report["quality"]["dsm"]["n_valid"] > 10000
