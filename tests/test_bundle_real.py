"""Window bundle adjustment on the real flights: every window converges below 1 px."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.config import load_config
from zedmap_gis.plugins import load_registry
from zedmap_gis.runner import Runner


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
    georef, stats = runner._solver.final_georef()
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
