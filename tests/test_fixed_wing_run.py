"""The pipeline on the simulator's fixed-wing flight (no gimbal, banked turns, 30 m relief), against the truth.

In the turns consecutive frames share little ground and windows can solve their
frames onto one point with a small reprojection error. The bundle gates must catch
them (their frames keep GNSS poses and get no depth map, and the report says
why), and the depth checks must keep wrong maps out of the DSM. With the gates
and checks off the same flight gave cameras 28 m (RMSE) from the truth and a DSM
73 m off at worst (RMSE 11.3 m); with them 2.7 m and 35 m (RMSE 5.3 m).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from zedmap_gis.commands.demo import pose_accuracy
from zedmap_gis.config import load_config
from zedmap_gis.io.cog import read_raster
from zedmap_gis.metrics import compare_dsm
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fixed_wing(tmp_path_factory):
    from zedmap_gis.simulate import SimParams, simulate

    out = tmp_path_factory.mktemp("fixed_wing")
    sim = simulate(out / "sim", SimParams.fixed_wing(frames=24, strips=2, width=1024, height=768,
                                                     relief_m=30.0, seed=2))
    reg = load_registry()
    over = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv), "camera": str(sim.camera_json)}}
    runner = Runner(load_config(reg, None, over), reg, out / "run")
    summary = runner.run(sorted(sim.images))
    return sim, runner, summary


def test_windows_that_collapse_in_the_turns_fall_back_and_are_reported(fixed_wing) -> None:
    sim, runner, summary = fixed_wing
    failed = [w for w in summary.windows if w.fallback]
    assert 0 < len(failed) < len(summary.windows)
    report = json.loads((runner.out_dir / "report.json").read_text())
    text = json.dumps(report)
    assert "apart where GNSS has them" in text  # the collapsed baseline, named in the report
    # A failed window gets no depth map, and every map not made or not fused has a reason.
    not_made = summary.depth_not_made
    assert {w.cluster for w in failed} <= {r["cluster"] for r in not_made}
    assert all(r["reason"] for r in not_made)
    # The frames the bundle adjustment kept are where the truth has them.
    acc = pose_accuracy(runner, {name: pose.C for name, pose in sim.poses.items()})
    assert acc["frames"] >= 10 and acc["relative_rmse_m"] < 6.0


def test_no_heights_tens_of_metres_off(fixed_wing) -> None:
    sim, runner, _ = fixed_wing
    res = compare_dsm(read_raster(runner.out_dir / "dsm.tif"), read_raster(sim.dsm), align="xyz")
    err = res["aligned"]
    assert err["rmse"] < 8.0 and err["abs_p95"] < 20.0 and err["max_abs"] < 50.0
    assert res["completeness"] > 0.4
    cov = json.loads((runner.out_dir / "report.json").read_text())["coverage"]
    assert cov["fraction"] > 0.4
    assert np.isfinite(cov["area_m2"]) and cov["area_m2"] > 0
