"""Window bundle adjustment on the real flights: every window converges below 1 px."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.config import load_config
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry


@pytest.mark.parametrize("dataset", ["toledo", "brighton_beach"])
def test_real_windows_converge(dataset: str, tmp_path: Path) -> None:
    from conftest import data_dir

    images = data_dir(dataset) / "images"
    reg = load_registry()
    cfg = load_config(reg, None, {"input": {"images": str(images)}}, stop_after="ba")
    runner = Runner(cfg, reg, tmp_path / "out", stop_after="ba")
    summary = runner.run(sorted(images.glob("*.JPG")))
    assert len(summary.windows) >= 4
    for w in summary.windows:
        assert not w.fallback, (w.cluster, w.stats.message)
        assert w.stats.converged and w.stats.rmse_final <= 1.0, (w.cluster, w.stats.rmse_final)
        assert w.anchors is not None and len(w.anchors) >= 100
    assert all(w.fixed for w in summary.windows[1:])  # the chain never broke
    saved = json.loads((tmp_path / "out" / "run_summary.json").read_text())
    assert [w["cluster"] for w in saved["windows"]] == [w.cluster for w in summary.windows]
    for w in saved["windows"]:
        assert {"rmse_initial", "rmse_final", "iterations", "n_points", "seconds", "converged"} <= set(w)
    georef, stats = runner.georef.final()
    assert stats["status"] == "ok" and 0.8 < georef.s < 1.25
    # The cluster members outside the windows get PnP poses (their features matched at
    # the lower member width); georeferenced, they sit as close to their GNSS fixes as
    # the adjusted frames do.
    clusters = {c.id: c for c in summary.clusters}
    members = [f for w in summary.windows for f in clusters[w.cluster].frames if f not in w.poses]
    if dataset == "toledo":  # Brighton's clusters are the windows themselves
        assert len(members) >= 5
    assert sum(len(w.localized) for w in summary.windows) >= 0.9 * len(members)

    def gnss_residual(f: int, pose) -> float:
        return float(np.hypot(*(georef.apply_pose(pose).C[:2] - runner.frames[f].position[:2])))

    adjusted = [gnss_residual(f, p) for w in summary.windows for f, p in w.poses.items() if f not in w.fixed]
    placed = [gnss_residual(f, p) for w in summary.windows for f, p in w.localized.items()]
    assert not placed or max(placed) < max(adjusted) + 2.0, (placed, adjusted)


def test_global_adjustment_diagnosis_on_brighton(tmp_path: Path) -> None:
    """benchmarks/bench_global_ba.py's pieces on real data: the windows' tie-points, recorded
    through ``WindowSolver.keep_tracks`` and merged across windows, re-adjusted all at once
    with radial distortion shared by the flight, agree better with Brighton's reference
    cloud than the windows' own (the diagnosis in benchmarks/HISTORY.md, 2026-12-15)."""
    import dataclasses
    import importlib.util

    import laspy
    from conftest import data_dir
    from scipy.spatial import cKDTree

    from zedmap_gis.bundle.final import merge_tracks
    from zedmap_gis.bundle.flight_adjust import flight_priors
    from zedmap_gis.stages import BAProblem

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_global_ba", root / "benchmarks" / "bench_global_ba.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    images = data_dir("brighton_beach") / "images"
    reg = load_registry()
    cfg = load_config(reg, None, {"input": {"images": str(images)}}, stop_after="ba")
    runner = Runner(cfg, reg, tmp_path / "out", stop_after="ba")
    runner.solver.keep_tracks()
    summary = runner.run(sorted(images.glob("*.JPG")))
    track_log = runner.solver.chain.track_log
    assert len(track_log) == len(summary.windows)
    pts, of, op, ouv, poses = merge_tracks(track_log)
    n_window_points = sum(len(r.points) for r in track_log)
    assert len(pts) < n_window_points  # points carried through the anchors are merged
    assert len(set(zip(of.tolist(), ouv[:, 0].tolist(), ouv[:, 1].tolist()))) == len(of)  # each pixel once
    assert set(poses) == {f for w in summary.windows for f in w.poses}

    frames, params, cam = runner.frames, runner.config.bundle, runner.flight.camera
    s = track_log[-1].scale[0]
    cam_m = dataclasses.replace(cam, width=round(cam.width * s), height=round(cam.height * s), fx=cam.fx * s,
                                fy=cam.fy * s, cx=(cam.cx + 0.5) * s - 0.5, cy=(cam.cy + 0.5) * s - 0.5)
    priors, axes = flight_priors(frames, track_log, runner.georef, params)  # GNSS at full weight, attitude
    problem = BAProblem(camera=cam_m, poses=dict(poses), fixed=set(), priors=priors, points=pts.copy(),
                        obs_frame=of, obs_point=op, obs_uv=(ouv + 0.5) * s - 0.5, huber_px=params.huber_px,
                        refine_intrinsics=("k1", "k2"), axis_priors=axes)
    sol = runner.solver.backend.solve(problem)
    assert sol.converged and sol.rmse_final < 0.5 * sol.rmse_initial and sol.rmse_final < 0.6

    las = laspy.read(str(data_dir("brighton_beach") / "reference_model.laz"))
    ref = np.c_[las.x, las.y, las.z]
    tree = cKDTree(ref[:, :2])
    origin = np.asarray(runner.local_frame.origin, dtype=float)
    before = bench.against_reference(bench.bending(poses, frames, params)[0].apply(pts) + origin, ref, tree)
    after = bench.against_reference(bench.bending(sol.poses, frames, params)[0].apply(sol.points) + origin,
                                    ref, tree)
    assert before["points"] > 3000 and after["points"] > 3000
    assert after["nmad_m"] < 0.85 * before["nmad_m"], (before, after)  # measured 0.447 -> 0.311 m
