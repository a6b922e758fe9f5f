"""The end-to-end benchmark script keeps working (a smoke run on two tiny frames; no timing asserts)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_quick_run(tmp_path: Path) -> None:
    results = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick", "--work", str(tmp_path / "work"),
         "--results", str(results)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads((results / "quick.json").read_text())
    row = data["rows"][0]
    assert row["returncode"] == 0
    assert row["per_frame"]["end_to_end"] > 0 and row["peak_rss_mib"] > 0
    assert {"cores", "memory_gib", "platform"} <= set(data["machine"])


def test_error_budget_splits_the_dsm_error(tmp_path: Path) -> None:
    """The error-budget benchmark on a tiny flight: fed the simulator's true depth maps, the
    same fusion and products give a DSM much closer to the truth than with stereo depth."""
    out = tmp_path / "budget.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_error_budget.py"), "--frames", "6", "--strips", "1",
         "--width", "480", "--out", str(out), "--keep", str(tmp_path / "work")],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    v = data["variants"]
    assert set(v) == {"stereo", "oracle-on-stereo-pixels", "oracle", "direct"}
    assert v["direct"]["align"] == "none" and v["direct"]["nmad_m"] < 0.05 * data["flight"]["gsd_m"]
    gsd = data["flight"]["gsd_m"]
    assert v["oracle"]["nmad_m"] < 0.3 * gsd < v["stereo"]["nmad_m"]
    assert v["oracle"]["rmse_m"] < 0.7 * v["stereo"]["rmse_m"]
    assert v["oracle"]["completeness"] > 0.7
    for r in v.values():
        assert abs(sum(b["share_of_cells"] for b in r["by_step_distance"]) - 1.0) < 1e-9
    assert "| oracle |" in proc.stdout
