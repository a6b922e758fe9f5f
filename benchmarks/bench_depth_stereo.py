"""Time per frame and accuracy of the ``stereo`` depth backend (and any other backend) at 1024 px.

1. Simulated flight (``zedmap_gis.simulate``, default 12 frames in two
   serpentine strips, 2000 x 1500, true poses): every middle frame whose two
   neighbours are in its strip is processed at ``--width`` (1024, as in the
   paper) with anchors sampled from the true depth (``--anchors`` corners,
   0.2 % noise, ``--bad`` fraction of wrong anchors). Reported per backend:
   time per frame (wall, best and median of ``--repeats``; CPU time; the
   stereo breakdown: rectify, SGM per pair, back-projection, merge + anchor
   check, fill), the median absolute relative depth error overall and on
   textured pixels, the valid and filled fractions, and the cross-frame
   consistency (paper 4.1): mean absolute height difference of the ground
   cells shared by middle frames three apart (consecutive three-frame
   clusters), in metres and GSDs (GSD of the processing width).
2. Real data (``--real``, default ``../shared/data/toledo`` when present): the
   pipeline's own bundle adjustment (``Runner(stop_after="ba")``), then the
   stereo depth of every cluster's middle frame at ``--width`` against the BA
   anchors: median relative difference on stereo pixels (not filled), and on
   20 % of the anchors held out of the request.

Prints tables and writes ``benchmarks/results/depth_stereo.json``::

    python benchmarks/bench_depth_stereo.py                      # sim + Toledo, 1024 px
    python benchmarks/bench_depth_stereo.py --no-real --frames 8  # quicker
    python benchmarks/bench_depth_stereo.py --backends stereo,unguided --set unguided.depth_weights=DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "depth_stereo.json"
DEFAULT_REAL = ROOT.parent / "shared" / "data" / "toledo"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--width", type=int, default=1024, help="processing width, pixels")
    p.add_argument("--frames", type=int, default=12, help="simulated frames")
    p.add_argument("--strips", type=int, default=2, help="simulated strips")
    p.add_argument("--sim-width", type=int, default=2000, help="simulated frame width, pixels")
    p.add_argument("--sim-height", type=int, default=1500, help="simulated frame height, pixels")
    p.add_argument("--seed", type=int, default=1, help="simulator seed")
    p.add_argument("--sim-dir", type=Path, default=None, help="reuse (or write) the simulated flight here")
    p.add_argument("--anchors", type=int, default=1500, help="anchors per frame (corner pixels)")
    p.add_argument("--noise", type=float, default=0.002, help="relative anchor noise (one sigma)")
    p.add_argument("--bad", type=float, default=0.0, help="fraction of wrong anchors")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per frame (best and median reported)")
    p.add_argument("--backends", default="stereo", help="comma-separated depth backends to measure")
    p.add_argument("--set", action="append", default=[], metavar="BACKEND.KEY=VALUE",
                   help="backend parameter override (repeatable)")
    p.add_argument("--real", type=Path, default=DEFAULT_REAL, help="real flight folder (with images/)")
    p.add_argument("--no-real", action="store_true", help="skip the real-data part")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON results file")
    return p.parse_args(argv)


def backend_params(name: str, width: int, overrides: list[str]) -> Any:
    """The backend's parameter dataclass with the ``--set`` overrides (the processing
    ``width`` is the requests', not the backend's)."""
    from zedmap_gis.config import build_dataclass, parse_overrides
    from zedmap_gis.plugins import load_registry

    reg = load_registry().get("depth_model", name)
    values = parse_overrides(overrides).get(name, {})
    return reg, build_dataclass(reg.impl.params_type, values, name)


def make_backend(name: str, width: int, overrides: list[str]) -> Any:
    reg, params = backend_params(name, width, overrides)
    return reg.impl.resolve_factory()(params, None)


def simulate_flight(args: argparse.Namespace) -> Path:
    from zedmap_gis.simulate import SimParams, simulate

    root = args.sim_dir or Path(tempfile.mkdtemp(prefix="bench_stereo_"))
    if (root / "truth" / "poses.json").exists():
        return root
    t = time.perf_counter()
    simulate(root, SimParams(frames=args.frames, strips=args.strips, width=args.sim_width,
                             height=args.sim_height, seed=args.seed, write_truth_rasters=False))
    print(f"simulated {args.frames} frames {args.sim_width}x{args.sim_height} in "
          f"{time.perf_counter() - t:.1f} s -> {root}", file=sys.stderr)
    return root


def triples(root: Path) -> list[tuple[int, int, int]]:
    """(previous, middle, next) frame indices with all three in one strip."""
    doc = json.loads((root / "truth" / "poses.json").read_text())
    strip = [f["strip"] for f in sorted(doc["frames"], key=lambda f: f["index"])]
    return [(i - 1, i, i + 1) for i in range(1, len(strip) - 1) if strip[i - 1] == strip[i] == strip[i + 1]]


def timing_breakdown(info: dict[str, Any]) -> dict[str, Any]:
    t = info.get("timings", {})
    pairs = info.get("pairs", [])
    return {
        "prepare": t.get("prepare"),
        "rectify": t.get("rectify"),
        "sgm_per_pair": [p.get("t_sgm") for p in pairs],
        "to_reference": t.get("to_reference"),
        "merge_and_check": t.get("merge"),
        "fill": t.get("fill"),
        "total": t.get("total"),
    }


def bench_sim(name: str, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    from zedmap_plugins.depth.stereo.evaluate import (
        SimFlight,
        cross_frame_consistency,
        depth_errors,
        make_request,
        truth_at,
    )

    flight = SimFlight.load(root)
    try:
        backend = make_backend(name, args.width, args.set)
    except Exception as exc:  # a backend whose weights or packages are missing
        return {"backend": name, "status": f"unavailable: {type(exc).__name__}: {exc}"}
    frames = []
    maps = {}
    for prev, mid, nxt in triples(root):
        names = flight.names
        req = make_request(flight, names[mid], [names[prev], names[nxt]], args.width, cluster=mid,
                           n=args.anchors, noise_rel=args.noise, bad_fraction=args.bad, seed=mid)
        walls, cpus, dm = [], [], None
        try:
            for _ in range(max(1, args.repeats)):
                t, c = time.perf_counter(), time.process_time()
                dm = backend.predict(req)
                walls.append(time.perf_counter() - t)
                cpus.append(time.process_time() - c)
        except Exception as exc:
            return {"backend": name, "status": f"failed: {type(exc).__name__}: {exc}"}
        truth = truth_at(flight.true_depth(names[mid]), dm.depth.shape[1], dm.depth.shape[0])
        err = depth_errors(dm, truth)
        maps[mid] = dm
        frames.append({
            "frame": names[mid], "neighbours": [names[prev], names[nxt]],
            "size": list(dm.depth.shape[::-1]),
            "wall_s_best": min(walls), "wall_s_median": float(np.median(walls)),
            "cpu_s_median": float(np.median(cpus)),
            "breakdown_s": timing_breakdown(dm.info) if name == "stereo" else None,
            "disparity_ranges": [p.get("disparity_range") for p in dm.info.get("pairs", [])],
            "filled": dm.info.get("filled_fraction"),
            "anchor_agreement": dm.info.get("anchor_agreement"),
            **err,
        })
    consistency = []
    for a in sorted(maps):
        if a + 3 in maps:
            c = cross_frame_consistency(maps[a], maps[a + 3])
            consistency.append({"frames": [flight.names[a], flight.names[a + 3]], **c})

    def agg(key: str, fn: Any = np.median) -> float:
        vals = [f[key] for f in frames if f.get(key) is not None]
        return float(fn(vals)) if vals else float("nan")

    summary = {
        "frames": len(frames),
        "wall_s_per_frame_best": agg("wall_s_best"),
        "wall_s_per_frame_median": agg("wall_s_median"),
        "cpu_s_per_frame": agg("cpu_s_median"),
        "median_rel": agg("median_rel"),
        "median_rel_textured": agg("median_rel_textured"),
        "worst_median_rel": agg("median_rel", np.max),
        "worst_median_rel_textured": agg("median_rel_textured", np.max),
        "valid": agg("valid"),
        "min_valid": agg("valid", np.min),
        "frac_gt_5pct": agg("frac_gt_5pct"),
        "filled": agg("filled"),
        "consistency_mean_abs_m": float(np.mean([c["mean_abs_m"] for c in consistency])) if consistency else None,
        "consistency_mean_abs_gsd": float(np.mean([c["mean_abs_gsd"] for c in consistency])) if consistency else None,
        "consistency_worst_gsd": float(np.max([c["mean_abs_gsd"] for c in consistency])) if consistency else None,
    }
    if name == "stereo":
        keys = ("prepare", "rectify", "to_reference", "merge_and_check", "fill", "total")
        summary["breakdown_s_median"] = {
            k: float(np.median([f["breakdown_s"][k] for f in frames])) for k in keys
        }
        summary["breakdown_s_median"]["sgm_per_pair"] = float(
            np.median([s for f in frames for s in f["breakdown_s"]["sgm_per_pair"] if s is not None]))
    _, params = backend_params(name, args.width, args.set)
    return {"backend": name, "status": "ok", "params": dataclasses.asdict(params), "summary": summary,
            "consistency": consistency, "per_frame": frames}


def bench_real(args: argparse.Namespace) -> dict[str, Any]:
    """Pipeline BA on a real flight, then stereo per cluster against the BA anchors."""
    from zedmap_plugins.depth.stereo.merge import sample_at

    from zedmap_gis.config import load_config
    from zedmap_gis.depth import build_request
    from zedmap_gis.model import Anchors
    from zedmap_gis.pipeline import Runner
    from zedmap_gis.plugins import load_registry

    images = args.real / "images"
    reg = load_registry()
    cfg = load_config(reg, None, {"input": {"images": str(images.resolve())}}, stop_after="ba")
    src = reg.create("frame_source", cfg.frame_source.name, cfg.frame_source.params, None)
    paths = list(src.paths(images))
    out_dir = Path(tempfile.mkdtemp(prefix="bench_stereo_real_"))
    t = time.perf_counter()
    runner = Runner(cfg, reg, out_dir, stop_after="ba")
    runner.run(paths, total=len(paths))
    t_ba = time.perf_counter() - t
    backend = make_backend("stereo", args.width, args.set)
    rows = []
    rng = np.random.default_rng(0)
    for cluster, window in zip(runner.clusters, runner.windows):
        row: dict[str, Any] = {"cluster": cluster.id, "middle": runner.frames[cluster.middle].name,
                               "fallback": window.fallback}
        rows.append(row)
        if window.anchors is None or len(window.anchors) == 0:
            row["status"] = "no anchors"
            continue
        req = build_request(cluster, window, runner.frames, args.width)
        row["neighbours"] = [runner.frames[v.frame].name for v in req.neighbours]
        row["anchors"] = len(req.anchors)
        t, c = time.perf_counter(), time.process_time()
        dm = backend.predict(req)
        row["wall_s"] = time.perf_counter() - t
        row["cpu_s"] = time.process_time() - c
        stereo = np.where(dm.confidence > backend.params.fill_confidence, dm.depth, np.nan)
        a = req.anchors
        rel = np.abs(sample_at(stereo, a.uv) - a.depth) / a.depth
        rel_all = np.abs(sample_at(dm.depth, a.uv) - a.depth) / a.depth
        ok, ok_all = np.isfinite(rel), np.isfinite(rel_all)
        row.update({
            "valid": dm.valid_fraction(), "filled": dm.info["filled_fraction"],
            "median_rel_diff_stereo_px": float(np.median(rel[ok])) if ok.any() else None,
            "p90_rel_diff_stereo_px": float(np.quantile(rel[ok], 0.9)) if ok.any() else None,
            "anchors_on_stereo_px": int(ok.sum()),
            "median_rel_diff_all_px": float(np.median(rel_all[ok_all])) if ok_all.any() else None,
            "disparity_ranges": [p.get("disparity_range") for p in dm.info["pairs"]],
        })
        # Held-out check: 20 % of the anchors are not given to the backend.
        hold = rng.random(len(a)) < 0.2
        part = Anchors(a.frame, a.uv[~hold], a.depth[~hold], a.sigma[~hold], a.points[~hold])
        dm_h = backend.predict(dataclasses.replace(req, anchors=part))
        rel_h = np.abs(sample_at(dm_h.depth, a.uv[hold]) - a.depth[hold]) / a.depth[hold]
        ok_h = np.isfinite(rel_h)
        row["median_rel_diff_held_out"] = float(np.median(rel_h[ok_h])) if ok_h.any() else None
        row["held_out_anchors"] = int(ok_h.sum())
        row["status"] = "ok"
    good = [r for r in rows if r.get("status") == "ok"]
    return {
        "images": str(images), "frames": len(runner.frames), "clusters": len(runner.clusters),
        "ba_seconds": t_ba,
        "median_rel_diff_stereo_px": float(np.median([r["median_rel_diff_stereo_px"] for r in good])) if good else None,
        "worst_rel_diff_stereo_px": float(np.max([r["median_rel_diff_stereo_px"] for r in good])) if good else None,
        "median_rel_diff_held_out": float(np.median([r["median_rel_diff_held_out"] for r in good])) if good else None,
        "valid_median": float(np.median([r["valid"] for r in good])) if good else None,
        "wall_s_median": float(np.median([r["wall_s"] for r in good])) if good else None,
        "cpu_s_median": float(np.median([r["cpu_s"] for r in good])) if good else None,
        "per_cluster": rows,
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import cv2

    root = simulate_flight(args)
    load0 = os.getloadavg()
    sim = [bench_sim(name.strip(), args, root) for name in args.backends.split(",") if name.strip()]
    real = None
    if not args.no_real:
        if (args.real / "images").is_dir():
            real = bench_real(args)
        else:
            real = {"status": f"skipped: {args.real / 'images'} not found"}
    data = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(),
                    "load_average_at_start": load0, "load_average_at_end": os.getloadavg()},
        "width": args.width,
        "simulation": {"frames": args.frames, "strips": args.strips, "size": [args.sim_width, args.sim_height],
                       "seed": args.seed, "anchors": args.anchors, "noise_rel": args.noise,
                       "bad_fraction": args.bad, "poses": "true", "repeats": args.repeats},
        "sim_results": sim,
        "real": real,
        "notes": ("wall times depend on the machine's load (other processes share the cores): "
                  "best-of-repeats is the least disturbed; cpu_s is the process CPU time of one "
                  "prediction (all threads)."),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n", encoding="utf-8")
    tmp.replace(args.out)

    print(f"\nsimulated flight, width {args.width}, {os.cpu_count()} cores, load {load0[0]:.1f}")
    hdr = (f"{'backend':12s} {'frames':>6s} {'wall best':>9s} {'wall med':>9s} {'cpu':>6s} {'med rel':>8s} "
           f"{'textured':>8s} {'valid':>6s} {'filled':>6s} {'>5%':>6s} {'cons m':>7s} {'cons GSD':>8s}")
    print(hdr)
    for r in sim:
        if r["status"] != "ok":
            print(f"{r['backend']:12s} {r['status']}")
            continue
        s = r["summary"]
        cons_m = s["consistency_mean_abs_m"] if s["consistency_mean_abs_m"] is not None else float("nan")
        cons_g = s["consistency_mean_abs_gsd"] if s["consistency_mean_abs_gsd"] is not None else float("nan")
        print(f"{r['backend']:12s} {s['frames']:6d} {s['wall_s_per_frame_best']:9.3f} "
              f"{s['wall_s_per_frame_median']:9.3f} {s['cpu_s_per_frame']:6.2f} {100 * s['median_rel']:7.3f}% "
              f"{100 * s['median_rel_textured']:7.3f}% {s['valid']:6.3f} {s['filled']:6.3f} "
              f"{100 * s['frac_gt_5pct']:5.2f}% {cons_m:7.3f} {cons_g:8.2f}")
        if "breakdown_s_median" in s:
            b = s["breakdown_s_median"]
            print("   stereo breakdown (median s): " + ", ".join(f"{k} {v:.3f}" for k, v in b.items()))
    if real is not None:
        print(f"\nreal flight {args.real}:")
        if "per_cluster" not in real:
            print("  " + real["status"])
        else:
            print(f"  BA {real['ba_seconds']:.1f} s, {real['clusters']} clusters")
            for r in real["per_cluster"]:
                if r.get("status") != "ok":
                    print(f"  cluster {r['cluster']}: {r.get('status')}")
                    continue
                print(f"  cluster {r['cluster']} {r['middle']}: anchors {r['anchors']}, valid {r['valid']:.3f}, "
                      f"median |z - z_anchor| / z_anchor {100 * r['median_rel_diff_stereo_px']:.3f}% (stereo px), "
                      f"{100 * r['median_rel_diff_held_out']:.3f}% (held out), wall {r['wall_s']:.2f} s")
            print(f"  median over clusters: {100 * real['median_rel_diff_stereo_px']:.3f}% "
                  f"(worst {100 * real['worst_rel_diff_stereo_px']:.3f}%), held out "
                  f"{100 * real['median_rel_diff_held_out']:.3f}%")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
