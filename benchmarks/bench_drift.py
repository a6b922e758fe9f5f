"""Pose-chain drift on long simulated flights (issue 4: "no drift").

Simulates serpentine flights (default 40 frames, 4 strips, 1024 x 768 px,
60 m, GNSS noise 2 m / 3 m), runs the pipeline up to the bundle adjustment,
aligns the adjusted camera centres to the true ones with a 7-parameter
similarity and reports, per flight, the overall centre RMSE and the RMSE of
each cluster (first and last side by side: no drift means the last is no
larger than the first). Prints a table, writes JSON.

    python benchmarks/bench_drift.py --seeds 1 2 3 --width 1024
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def run_one(root: Path, seed: int, frames: int, strips: int, width: int,
            overrides: dict[str, Any]) -> dict[str, Any]:
    from zedmap_gis.commands.demo import adjusted_centres
    from zedmap_gis.config import load_config
    from zedmap_gis.geometry import similarity_transform
    from zedmap_gis.pipeline import Runner
    from zedmap_gis.plugins import load_registry
    from zedmap_gis.simulate import SimParams, simulate

    sim = simulate(root / "flight", SimParams(frames=frames, strips=strips, width=width,
                                              height=width * 3 // 4, seed=seed))
    reg = load_registry()
    over: dict[str, Any] = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv),
                                      "camera": str(sim.camera_json)}}
    for section, values in overrides.items():
        over.setdefault(section, {}).update(values)
    cfg = load_config(reg, None, over, stop_after="ba")
    t = time.perf_counter()
    runner = Runner(cfg, reg, root / "out", stop_after="ba")
    summary = runner.run(sorted(sim.images))
    seconds = time.perf_counter() - t
    est, tru, win = adjusted_centres(runner, {name: pose.C for name, pose in sim.poses.items()})
    s, R, tr = similarity_transform(est, tru)
    err = np.linalg.norm(s * est @ R.T + tr - tru, axis=1)
    per = [float(np.sqrt(np.mean(err[win == c] ** 2))) for c in np.unique(win)]
    return {
        "seed": seed, "frames": frames, "strips": strips, "width": width, "seconds": seconds,
        "windows": len(summary.windows), "fallback_windows": sum(w.fallback for w in summary.windows),
        "max_window_rmse_px": max((w.stats.rmse_final for w in summary.windows if not w.fallback), default=None),
        "centre_rmse_m": float(np.sqrt(np.mean(err**2))), "per_cluster_rmse_m": per,
        "first_m": per[0], "last_m": per[-1], "relative_to_height": float(np.sqrt(np.mean(err**2))) / 60.0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--strips", type=int, default=4)
    ap.add_argument("--width", type=int, default=1024, help="simulated frame width (pixels)")
    ap.add_argument("--set", default="{}", help='config overrides as JSON, e.g. \'{"matching": {"min_width": 1024}}\'')
    ap.add_argument("--out", type=Path, default=RESULTS / "drift.json")
    args = ap.parse_args(argv)
    overrides = json.loads(args.set)
    rows = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory(prefix=f"bench_drift_{seed}_") as tmp:
            rows.append(run_one(Path(tmp), seed, args.frames, args.strips, args.width, overrides))
        r = rows[-1]
        print(f"seed {seed}: {r['windows']} windows ({r['fallback_windows']} fallback), "
              f"{r['seconds']:.1f} s", flush=True)
    print(f"\nCamera-centre RMSE after similarity alignment ({args.frames} frames, {args.strips} strips, "
          f"{args.width} px, overrides {overrides or 'none'})")
    print(f"{'seed':>4s} {'overall cm':>10s} {'% of H':>7s} {'first cm':>8s} {'last cm':>8s} {'max px':>7s}  "
          "per cluster cm")
    for r in rows:
        print(f"{r['seed']:4d} {r['centre_rmse_m'] * 100:10.1f} {r['relative_to_height'] * 100:7.3f} "
              f"{r['first_m'] * 100:8.1f} {r['last_m'] * 100:8.1f} {r['max_window_rmse_px']:7.2f}  "
              + " ".join(f"{v * 100:.1f}" for v in r["per_cluster_rmse_m"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = args.out.with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "args": vars(args) | {"out": str(args.out)},
                                   "rows": rows}, indent=2))
    tmp_out.replace(args.out)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
