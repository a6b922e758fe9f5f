"""Marker distances (paper Eq. 4) with and without ground control points, on simulated flights.

The paper georeferences with GNSS and the gimbal attitudes alone; their noise
leaves a common tilt, scale and shift. Eq. 4 compares separations between
markers, which a shift does not change but a tilt and a scale error do. For
each simulated flight (the demo's: 12 frames, 2 strips, 1024 x 768, by default
seeds 0, 1 and 2) this maps the flight

* ``gnss``: as the paper does (GNSS 2 m / 3 m, gimbal 0.2 degrees one sigma);
* ``gnss, exact gimbal``: the same flight simulated with exact gimbal angles
  (``--imu-sigma 0``): what the attitude noise costs;
* ``control N``: with N of the markers as ground control points
  (``--gcp``, spread over the area, among those seen in three images or more,
  as ``zedmap demo --control N`` picks them), the others as check points.

For every run: Eq. 4 over the check points (all markers without control),
the part of the markers' height errors a plane explains (the tilt, mrad, and
the spread left after removing it), and the camera centres' absolute error
against the simulator's poses.

Prints a table and writes ``benchmarks/results/control.json``::

    python benchmarks/bench_control.py                    # seeds 0 1 2, control 4 and 5
    python benchmarks/bench_control.py --seeds 0 --control 4
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from zedmap_gis.georef.control import choose_control_points  # noqa: E402
from zedmap_gis.metrics import evaluate_markers, parse_gcp_list, read_poses  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "control.json"
ZEDMAP = [sys.executable, "-m", "zedmap_gis.cli"]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="simulator seeds")
    p.add_argument("--control", type=int, nargs="+", default=[4, 5], help="numbers of control points")
    p.add_argument("--frames", type=int, default=12, help="simulated frames (the demo's 12)")
    p.add_argument("--strips", type=int, default=2, help="simulated strips")
    p.add_argument("--width", type=int, default=1024, help="frame width, pixels")
    p.add_argument("--no-exact-gimbal", action="store_true", help="skip the exact-gimbal flights")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON result file")
    p.add_argument("--keep", type=Path, default=None, help="keep the flights and runs here")
    return p.parse_args(argv)


def zedmap(*args: str) -> None:
    proc = subprocess.run([*ZEDMAP, *args, "--progress", "none", "-q"], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"zedmap {' '.join(args[:2])} failed: {proc.stderr.strip()[-500:]}")


def simulate(out: Path, seed: int, args: argparse.Namespace, imu_sigma: float | None = None) -> Path:
    extra = ["--imu-sigma", str(imu_sigma)] if imu_sigma is not None else []
    zedmap("simulate", str(out), "--frames", str(args.frames), "--strips", str(args.strips),
           "--width", str(args.width), "--height", str(round(args.width * 0.75)), "--seed", str(seed), *extra)
    return out


def tilt(markers: dict[str, Any]) -> dict[str, float]:
    """Plane fitted to the measured markers' height errors: its slopes (mrad) and the spread
    (standard deviation, m) of the errors before and after removing it."""
    rows = [(m["reference"], m["error"]) for m in markers.values() if m["status"] == "measured"]
    if len(rows) < 4:
        return {"n": len(rows)}
    ref = np.array([r for r, _ in rows])
    err = np.array([e for _, e in rows])
    A = np.column_stack([ref[:, 0] - ref[:, 0].mean(), ref[:, 1] - ref[:, 1].mean(), np.ones(len(ref))])
    c = np.linalg.lstsq(A, err[:, 2], rcond=None)[0]
    return {"n": len(rows), "slope_mrad": float(1e3 * np.hypot(c[0], c[1])),
            "z_std_m": float(err[:, 2].std()), "z_std_after_plane_m": float(np.std(err[:, 2] - A @ c))}


def run_one(flight: Path, out: Path, control: int) -> dict[str, Any]:
    gcp = parse_gcp_list(flight / "gcp_list.txt")
    args = [str(flight / "images"), "-o", str(out), "--gnss", str(flight / "gnss.csv"),
            "--camera", str(flight / "camera.json")]
    names: list[str] = []
    if control:
        names = choose_control_points(gcp, control)
        checks = sorted(set(gcp.markers) - set(names))
        args += ["--gcp", str(flight / "gcp_list.txt"), "--check-points", ",".join(checks)]
    t0 = time.monotonic()
    zedmap("run", *args)
    seconds = time.monotonic() - t0
    poses = read_poses(out)
    ev = evaluate_markers(gcp, poses)
    sep = ev["separations"]
    truth = read_poses(flight / "truth" / "poses.json")
    d = np.array([p.pose.C - truth.frames[n].pose.C for n, p in poses.frames.items() if n in truth.frames])
    report = json.loads((out / "report.json").read_text())
    ctl = report["run"]["georef"].get("control") or {}
    return {
        "control_requested": names,
        "control_used": ev["control"],
        "control_rmse_xy_z_m": [ctl.get("rmse_xy_m"), ctl.get("rmse_z_m")] if ctl else None,
        "check_points": sep["n_markers"],
        "pairs": sep["n_pairs"],
        "mean_err_xy_m": sep["mean_err_xy"], "mean_err_z_m": sep["mean_err_z"],
        "mean_rel_xy_pct": sep["mean_rel_xy"], "mean_rel_z_pct": sep["mean_rel_z"],
        "tilt": tilt(ev["markers"]),
        "centres_rmse_xy_m": float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))),
        "centres_rmse_z_m": float(np.sqrt(np.mean(d[:, 2] ** 2))),
        "seconds": seconds,
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    work_ctx = tempfile.TemporaryDirectory(prefix="zedmap_bench_control_") if args.keep is None else None
    work = Path(work_ctx.name) if work_ctx else args.keep
    work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    try:
        for seed in args.seeds:
            flight = simulate(work / f"flight_s{seed}", seed, args)
            variants: list[tuple[str, Path, int]] = [("gnss", flight, 0)]
            if not args.no_exact_gimbal:
                variants.append(("gnss, exact gimbal", simulate(work / f"flight_s{seed}_imu0", seed, args, 0.0), 0))
            variants += [(f"control {n}", flight, n) for n in args.control]
            for label, fl, n in variants:
                res = run_one(fl, work / f"run_s{seed}_{label.replace(' ', '_').replace(',', '')}", n)
                rows.append({"seed": seed, "variant": label, **res})
                print(f"seed {seed} {label:<20} vertical {res['mean_rel_z_pct']:.2f} % "
                      f"({res['mean_err_z_m']:.3f} m), horizontal {res['mean_rel_xy_pct']:.2f} %, "
                      f"{res['check_points']} check points", file=sys.stderr)
    finally:
        if work_ctx is not None:
            work_ctx.cleanup()
    doc = {
        "benchmark": "control",
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "flight": {"frames": args.frames, "strips": args.strips, "width": args.width},
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print("| seed | georeference | check points | vertical Eq. 4 % (m) | horizontal Eq. 4 % (m) | "
          "tilt mrad | height spread after the tilt m | camera centres xy / z m |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = r["tilt"]
        print(f"| {r['seed']} | {r['variant']} | {r['check_points']} | {r['mean_rel_z_pct']:.2f} "
              f"({r['mean_err_z_m']:.3f}) | {r['mean_rel_xy_pct']:.2f} ({r['mean_err_xy_m']:.3f}) | "
              f"{t.get('slope_mrad', float('nan')):.2f} | {t.get('z_std_after_plane_m', float('nan')):.3f} | "
              f"{r['centres_rmse_xy_m']:.2f} / {r['centres_rmse_z_m']:.2f} |")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
