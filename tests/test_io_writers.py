"""zedmap_gis.io's atomic writers and JSON cleaning, and the report writer's pure helpers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.io import atomic_path, json_ready, write_bytes_atomic, write_json_atomic, write_text_atomic
from zedmap_gis.io.geojson import feature_collection


def test_json_ready_numpy_paths_and_non_finite() -> None:
    obj = {1: np.float32(0.5), "a": (np.int64(3), float("nan")), "p": Path("/x/y"),
           "arr": np.array([[1.0, np.inf]]), "nested": [{"z": np.bool_(True)}]}
    assert json_ready(obj) == {"1": 0.5, "a": [3, None], "p": "/x/y", "arr": [[1.0, None]],
                               "nested": [{"z": True}]}
    marker = object()
    assert json_ready({"o": marker})["o"] is marker  # unknown values are left alone...
    assert json_ready({"o": {1, 2}, "s": "x", "n": None}, default=str) == {"o": "{1, 2}", "s": "x", "n": None}


def test_atomic_writers_leave_no_temporary_files(tmp_path: Path) -> None:
    p = write_json_atomic(tmp_path / "sub" / "a.json", {"x": np.float64(math.nan), "y": np.arange(2)})
    assert json.loads(p.read_text()) == {"x": None, "y": [0, 1]} and p.read_text().endswith("\n")
    assert write_text_atomic(tmp_path / "t.txt", "é\n").read_bytes() == "é\n".encode()
    assert write_bytes_atomic(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    with pytest.raises(ValueError), atomic_path(tmp_path / "t.txt") as tmp:  # a failed write...
        tmp.write_text("half")
        raise ValueError("interrupted")
    assert (tmp_path / "t.txt").read_text() == "é\n"  # ...keeps the old file and leaves no temporary
    assert sorted(q.name for q in tmp_path.rglob("*")) == ["a.json", "b.bin", "sub", "t.txt"]


def test_feature_collection_metadata() -> None:
    fc = feature_collection([], "cameras", None, metric=True)
    assert fc == {"type": "FeatureCollection", "name": "cameras",
                  "zedmap": {"project_crs": None, "origin": None, "georeferenced": False, "metric": True},
                  "features": []}


def test_report_residual_numbers() -> None:
    pytest.importorskip("matplotlib")
    from zedmap_plugins.writers.report.numbers import histogram_top, residual_summary

    e = np.linspace(0.0, 2.0, 201)
    s = residual_summary(e)
    assert s["n"] == 201 and s["rmse"] == pytest.approx(math.sqrt(np.mean(e * e)))
    assert s["median"] == pytest.approx(1.0) and s["max"] == 2.0 and s["p95"] == pytest.approx(1.9)
    h = s["histogram"]
    assert len(h["counts"]) == 40 and sum(h["counts"]) == 201 and h["edges"][-1] == histogram_top(e)
    assert residual_summary(np.zeros(0)) == {"n": 0, "units": "pixels at the matching resolution"}
