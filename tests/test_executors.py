"""Executors: serial, threads and a dask cluster of worker processes give the same depth maps."""

from __future__ import annotations

import numpy as np
import pytest

from zedmap_gis.config import load_config
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry


def _depth_maps(sim, out, executor: str) -> dict[int, np.ndarray]:
    reg = load_registry()
    over = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv), "camera": str(sim.camera_json)},
            "depth": {"width": 320}, "executor": {"name": executor, "workers": 2}}
    cfg = load_config(reg, None, over, stop_after="depth")
    runner = Runner(cfg, reg, out, stop_after="depth")
    summary = runner.run(sorted(sim.images))
    assert len(summary.clusters) >= 2
    maps = {}
    for path in sorted((out / "work").glob("depth_*.npz")):
        with np.load(path) as z:
            maps[int(z["cluster"])] = z["depth"]
    assert len(maps) == len(summary.clusters)
    return maps


@pytest.mark.parametrize("executor", ["thread", "dask"])
def test_executors_agree_with_serial(sim_flight, tmp_path, executor: str) -> None:
    reg = load_registry()
    if executor not in reg.names("executor") or not reg.get("executor", executor).impl.available():
        pytest.skip(f"executor {executor} not installed")
    serial = _depth_maps(sim_flight, tmp_path / "serial", "serial")
    other = _depth_maps(sim_flight, tmp_path / executor, executor)
    assert serial.keys() == other.keys()
    for k in serial:
        a, b = serial[k], other[k]
        assert a.shape == b.shape
        assert np.array_equal(np.isfinite(a), np.isfinite(b))
        assert np.nanmax(np.abs(a - b)) < 1e-4
