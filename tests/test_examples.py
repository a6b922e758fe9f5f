"""The examples work: the config file, the Python streaming API, and an installed third-party plugin."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from zedmap_gis.config import load_config
from zedmap_gis.plugins import load_registry

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
ZEDMAP = str(Path(sys.executable).with_name("zedmap"))


def test_example_config_validates() -> None:
    cfg = load_config(load_registry(), EXAMPLES / "run_config.toml")
    assert cfg.matcher.name == "sift" and cfg.bundle.anchor_frames == 4
    assert not cfg.deprecations  # the example uses the current layout
    assert cfg.products.writers == ["cog", "laz", "geojson", "poses", "report"]


def test_stream_api_example(toledo: Path, tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "stream_api.py"), str(toledo), str(tmp_path / "out"),
         "--stop-after", "clusters"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "cluster 0: frames" in proc.stdout and "22 frames" in proc.stdout


def test_installed_thirdparty_plugin_runs_in_the_pipeline(sim_flight, tmp_path: Path) -> None:
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(site),
         str(EXAMPLES / "thirdparty_plugin")],
        check=True, capture_output=True, text=True, timeout=600,
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    listing = json.loads(subprocess.run([ZEDMAP, "plugins", "--json"], capture_output=True, text=True,
                                        env=env, check=True).stdout)
    assert ("plane", "zedmap-plane-depth") in {(i["name"], i["package"]) for i in listing["depth_model"]}
    out = tmp_path / "out"
    sim = sim_flight
    proc = subprocess.run(
        [ZEDMAP, "run", str(sim.images_dir), "-o", str(out), "--gnss", str(sim.gnss_csv), "--camera",
         str(sim.camera_json), "--depth", "plane", "--width", "320", "--set", "depth_model.iterations=3"],
        capture_output=True, text=True, env=env, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    used = json.loads((out / "used_config.json").read_text())
    assert used["depth_model"]["name"] == "plane" and used["depth_model"]["iterations"] == 3
    events = [json.loads(line) for line in (out / "run_log.jsonl").read_text().splitlines()]
    done = [e for e in events if e["event"] == "depth_done"]
    assert done and all(e["valid"] > 0.5 for e in done)
    assert (out / "dsm.tif").exists()
