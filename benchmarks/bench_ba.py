"""Bundle adjustment: the backends against each other, and this BA against pycolmap's mapping.

1. Solver comparison (synthetic windows, the ones of
   ``tests/test_bundle_backends.py``: nadir strips 60 m up, 1000 x 750 px,
   f = 700 px, k1 = -0.02, k2 = 0.005, 0.3 px noise, 2 % gross outliers,
   perturbed start). Cases: ``gnss`` (nothing fixed, GNSS sigma 2 m / 3 m +
   1-degree axis priors), ``anchored`` (first camera and its points fixed),
   ``intrinsics`` (anchored, focal 2 % off and k1 = k2 = 0 to recover). Per
   installed backend (plus ``scipy``'s ``trf`` variant and ``colmap``'s
   ``pose_prior`` mode): wall time (s), iterations, converged, final RMSE
   (px, all observations), RMSE on clean observations of free points (px),
   camera-centre error against the truth (m) and, for ``gnss``, against the
   "prior oracle" (the true shape placed by the priors alone: where an exact
   minimiser must put the cameras), baseline-ratio error (``anchored``), k1/k2.

2. This BA against pycolmap's incremental mapping on the same real frames
   (``../shared/data/toledo/images`` and ``../shared/data/brighton_beach/images``
   resized to ``--width`` pixels, EXIF and XMP kept, written to a temp
   folder, so both pipelines read the same pixels): pycolmap's full pipeline
   (``extract_features`` with one shared camera, ``match_exhaustive`` or
   ``match_sequential``, ``incremental_mapping``), timed per stage; ours up to
   BA (``Runner(stop_after="ba")``: ingestion, clustering, SIFT matching at
   ``--downsample`` of the copies, window BA, georeference), timed as a whole.
   "Ours" centres are the bundle-adjusted window frames (also reported: with
   the cluster members placed by PnP on the window tie-points).
   Reported: time per frame of each (wall and CPU seconds of the process,
   all threads; the machine's load average is recorded, as other jobs inflate
   wall times) and the ratios pycolmap / ours; frames
   registered / adjusted; camera centres of the frames both placed, COLMAP's
   aligned onto ours by a 7-parameter similarity: RMSE and max of the
   differences (metres, our georeferenced frame) and the similarity's scale;
   for context, each set's RMSE to the GNSS positions after its own
   similarity fit (ours without a refit: it is already georeferenced).
   Frames COLMAP fails to register, and our fallback windows (GNSS-only
   poses), are reported and left out of the comparison.

Prints tables and writes ``benchmarks/results/ba.json``::

    python benchmarks/bench_ba.py                 # both parts
    python benchmarks/bench_ba.py --no-real       # solver comparison only
    python benchmarks/bench_ba.py --datasets toledo --colmap-matching sequential
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "ba.json"
sys.path.insert(0, str(ROOT / "tests"))  # the synthetic windows of the backend tests


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="synthetic window seeds")
    p.add_argument("--points", type=int, default=1500, help="points per synthetic window")
    p.add_argument("--no-synthetic", action="store_true", help="skip the solver comparison")
    p.add_argument("--no-real", action="store_true", help="skip the pycolmap comparison")
    p.add_argument("--datasets", nargs="+", default=["toledo", "brighton_beach"],
                   help="folders under ../shared/data with images/")
    p.add_argument("--width", type=int, default=1200,
                   help="width of the resized copies, pixels; 0: the original frames, each tool at its defaults")
    p.add_argument("--downsample", type=float, default=None,
                   help="our matcher's downsample (default 1.0 on resized copies: the same pixels as COLMAP; "
                        "the pipeline's own default on the original frames)")
    p.add_argument("--ours", choices=["ba", "all"], default="ba",
                   help="our pipeline up to BA, or end to end (depth, fusion, products)")
    p.add_argument("--backend", default="scipy", help="our BA backend in the real-data part")
    p.add_argument("--colmap-matching", choices=["exhaustive", "sequential"], default="exhaustive")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON results file")
    p.add_argument("--keep", action="store_true",
                   help="keep each data set's work folder (resized copies, COLMAP database and model, our run)")
    return p.parse_args(argv)


# --------------------------------------------------------------------------
# 1. Solver comparison on synthetic windows
# --------------------------------------------------------------------------
def solver_variants() -> list[tuple[str, str, Any]]:
    """(label, registry name, params) for every installed backend and its variants."""
    from zedmap_gis.plugins import load_registry

    out = []
    for r in load_registry().all("bundle_adjuster"):
        if not r.impl.available():
            continue
        params = r.impl.params_type()
        out.append((r.impl.name, r.impl.name, params))
        if r.impl.name == "scipy":
            out.append(("scipy-trf", "scipy", dataclasses.replace(params, method="trf")))
        if r.impl.name == "colmap":
            out.append(("colmap-pose_prior", "colmap", dataclasses.replace(params, prior_mode="pose_prior")))
    return out


def bench_solvers(args: argparse.Namespace) -> list[dict[str, Any]]:
    from test_bundle_backends import make_window, prior_oracle

    from zedmap_gis.plugins import load_registry
    from zedmap_gis.stages import StageContext

    reg = load_registry()
    variants = solver_variants()
    cases = [("gnss", 3), ("gnss", 4), ("anchored", 3), ("anchored", 4), ("intrinsics", 3), ("intrinsics", 4)]
    rows = []
    for case, n_cams in cases:
        for seed in args.seeds:
            w = make_window(n_cams=n_cams, n_points=args.points, case=case, seed=seed)
            p = w.problem
            oracle = prior_oracle(w) if case == "gnss" else None
            free_obs = ~p.fixed_points[p.obs_point]
            frames = sorted(w.true_poses)
            for label, name, params in variants:
                backend = reg.create("bundle_adjuster", name, params, StageContext(out_dir=Path(tempfile.gettempdir())))
                t = time.perf_counter()
                sol = backend.solve(p)
                wall = time.perf_counter() - t
                clean = w.clean & free_obs
                row: dict[str, Any] = {
                    "backend": label, "case": case, "cameras": n_cams, "seed": seed,
                    "points": len(p.points), "observations": len(p.obs_point),
                    "wall_s": wall, "seconds_reported": sol.seconds, "iterations": sol.iterations,
                    "converged": bool(sol.converged), "rmse_initial_px": sol.rmse_initial,
                    "rmse_final_px": sol.rmse_final,
                    "rmse_clean_free_px": float(np.sqrt(np.mean((sol.residuals[clean] ** 2).sum(1)))),
                    "centre_err_max_m": float(max(np.linalg.norm(sol.poses[f].C - w.true_poses[f].C)
                                                  for f in frames)),
                    "message": sol.message[:200],
                }
                if oracle is not None:
                    row["oracle_dist_max_m"] = float(max(np.linalg.norm(sol.poses[f].C - oracle[f])
                                                         for f in frames))
                if case != "gnss":
                    tb = np.linalg.norm(w.true_poses[frames[-1]].C - w.true_poses[frames[0]].C)
                    eb = np.linalg.norm(sol.poses[frames[-1]].C - sol.poses[frames[0]].C)
                    row["baseline_ratio_err"] = float(eb / tb - 1.0)
                if case == "intrinsics":
                    row.update({"f_px": sol.camera.fx, "k1": sol.camera.k1, "k2": sol.camera.k2})
                rows.append(row)
                print(f"  {case:10s} {n_cams} cams seed {seed} {label:18s} {wall:7.2f} s  it {sol.iterations:4d}  "
                      f"conv {sol.converged!s:5s} rmse {sol.rmse_final:.3f} px  "
                      f"clean {row['rmse_clean_free_px']:.3f} px"
                      + (f"  oracle {row['oracle_dist_max_m']:.3f} m" if oracle is not None else "")
                      + (f"  baseline {1e3 * row['baseline_ratio_err']:+.2f} permil" if case != "gnss" else ""),
                      flush=True)
    return rows


def summarise_solvers(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median over seeds per (backend, case, cameras)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["case"], r["cameras"], r["backend"]), []).append(r)
    out = []
    for (case, n, backend), rs in groups.items():
        s: dict[str, Any] = {"case": case, "cameras": n, "backend": backend, "runs": len(rs),
                             "converged": sum(r["converged"] for r in rs)}
        for k in ("wall_s", "iterations", "rmse_final_px", "rmse_clean_free_px", "centre_err_max_m",
                  "oracle_dist_max_m", "baseline_ratio_err"):
            vals = [r[k] for r in rs if k in r]
            if vals:
                s[k] = float(np.median(vals))
        if case in ("gnss",):
            s["oracle_dist_worst_m"] = float(max(r["oracle_dist_max_m"] for r in rs))
        out.append(s)
    print("\nSolver comparison (median over seeds)")
    print(f"{'case':10s} {'cams':>4s} {'backend':18s} {'conv':>5s} {'time s':>8s} {'iter':>6s} {'rmse px':>8s} "
          f"{'clean px':>8s} {'C err m':>8s} {'oracle m':>9s} {'base %o':>8s}")
    for s in out:
        print(f"{s['case']:10s} {s['cameras']:4d} {s['backend']:18s} {s['converged']:>2d}/{s['runs']:<2d} "
              f"{s['wall_s']:8.2f} {s['iterations']:6.0f} {s['rmse_final_px']:8.3f} {s['rmse_clean_free_px']:8.3f} "
              f"{s['centre_err_max_m']:8.3f} "
              + (f"{s['oracle_dist_max_m']:9.3f}" if "oracle_dist_max_m" in s else f"{'':9s}")
              + (f" {1e3 * s['baseline_ratio_err']:+8.2f}" if "baseline_ratio_err" in s else ""))
    return out


# --------------------------------------------------------------------------
# 2. This BA against pycolmap's incremental mapping
# --------------------------------------------------------------------------
def resized_copies(src: Path, dst: Path, width: int) -> list[Path]:
    """JPEG copies of ``src``'s images ``width`` pixels wide, EXIF and XMP kept."""
    from PIL import Image

    dst.mkdir(parents=True, exist_ok=True)
    out = []
    for p in sorted(src.iterdir()):
        if p.suffix.lower() not in (".jpg", ".jpeg"):
            continue
        with Image.open(p) as im:
            h = int(round(im.height * width / im.width))
            small = im.convert("RGB").resize((width, h), Image.Resampling.LANCZOS)
            kw: dict[str, Any] = {"quality": 95}
            if "exif" in im.info:
                kw["exif"] = im.info["exif"]
            xmp = im.info.get("xmp") or im.info.get("XML:com.adobe.xmp")
            if xmp:
                kw["xmp"] = xmp if isinstance(xmp, bytes) else str(xmp).encode()
            small.save(dst / p.name, "JPEG", **kw)
        out.append(dst / p.name)
    return out


def run_colmap(images: Path, work: Path, matching: str) -> dict[str, Any]:
    """pycolmap's extraction, matching and incremental mapping; centres by image name."""
    import pycolmap

    pycolmap.logging.minloglevel = 1  # warnings and errors only (glog levels)
    db = work / "colmap.db"
    out = work / "colmap_sparse"
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    c0 = time.process_time()
    t = time.perf_counter()
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, device=pycolmap.Device.cpu)
    times["extract_features"] = time.perf_counter() - t
    t = time.perf_counter()
    if matching == "exhaustive":
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
    times[f"match_{matching}"] = time.perf_counter() - t
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(db, images, out)
    times["incremental_mapping"] = time.perf_counter() - t
    result: dict[str, Any] = {"times_s": times, "total_s": sum(times.values()),
                              "cpu_s": time.process_time() - c0, "models": len(models)}
    if not models:
        result["centres"] = {}
        result["message"] = "incremental mapping produced no model"
        return result
    best = max(models.values(), key=lambda r: r.num_reg_images())
    result["centres"] = {best.image(i).name: np.asarray(best.image(i).projection_center(), float)
                         for i in best.reg_image_ids()}
    result["registered"] = best.num_reg_images()
    result["model_sizes"] = sorted((m.num_reg_images() for m in models.values()), reverse=True)
    result["mean_reprojection_error_px"] = float(best.compute_mean_reprojection_error())
    result["points3D"] = best.num_points3D()
    return result


def run_ours(images: Path, work: Path, downsample: float | None, backend: str,
             stop_after: str = "ba") -> dict[str, Any]:
    """Our pipeline up to BA (or end to end); georeferenced camera centres by image name."""
    from zedmap_gis.config import load_config
    from zedmap_gis.pipeline import Runner
    from zedmap_gis.plugins import load_registry

    reg = load_registry()
    overrides: dict[str, Any] = {"input": {"images": str(images)}, "matcher": {"name": "sift"},
                                 "bundle_adjuster": {"name": backend}}
    if downsample is not None:
        overrides["matching"] = {"downsample": downsample}
    cfg = load_config(reg, None, overrides, stop_after=stop_after)
    src = reg.create("frame_source", cfg.frame_source.name, cfg.frame_source.params, None)
    paths = list(src.paths(images))
    t, c0 = time.perf_counter(), time.process_time()
    runner = Runner(cfg, reg, work / "ours", stop_after=stop_after)
    summary = runner.run(paths, total=len(paths))
    total, cpu = time.perf_counter() - t, time.process_time() - c0
    georef, gstats = runner.georef.final()
    centres: dict[str, np.ndarray] = {}  # bundle-adjusted window frames
    localized: dict[str, np.ndarray] = {}  # cluster members placed by PnP on the tie-points
    n_fallback = 0
    for win in summary.windows:  # later windows overwrite: a frame's last adjustment wins
        if win.fallback:
            n_fallback += 1
            continue
        for f, pose in win.poses.items():
            if f in win.fixed:
                continue
            world = georef.apply_pose(pose) if georef is not None else pose
            centres[runner.frames[f].name] = np.asarray(world.C, float)
        for f, pose in getattr(win, "localized", {}).items():
            world = georef.apply_pose(pose) if georef is not None else pose
            localized[runner.frames[f].name] = np.asarray(world.C, float)
    gnss = {fr.name: np.asarray(fr.position, float) for fr in summary.frames if fr.position is not None}
    return {
        "total_s": total, "cpu_s": cpu, "frames": len(summary.frames), "windows": len(summary.windows),
        "fallback_windows": n_fallback, "centres": centres, "gnss": gnss,
        "placed": {**localized, **centres},
        "timings": summary.timings, "georef": {k: v for k, v in gstats.items() if isinstance(v, (int, float, str))},
        "ba_rmse_px": [w.stats.rmse_final for w in summary.windows if not w.fallback],
    }


def compare_centres(ours: dict[str, np.ndarray], colmap: dict[str, np.ndarray],
                    gnss: dict[str, np.ndarray]) -> dict[str, Any]:
    """COLMAP's centres aligned onto ours (7-parameter similarity); differences in metres."""
    from zedmap_gis.geometry import similarity_transform

    common = sorted(set(ours) & set(colmap))
    out: dict[str, Any] = {"common_frames": len(common)}
    if len(common) < 3:
        out["message"] = "fewer than 3 frames placed by both: no alignment"
        return out
    a = np.stack([colmap[n] for n in common])
    b = np.stack([ours[n] for n in common])
    s, R, t = similarity_transform(a, b)
    d = np.linalg.norm(s * a @ R.T + t - b, axis=1)
    out.update({"rmse_m": float(np.sqrt(np.mean(d**2))), "max_m": float(d.max()),
                "median_m": float(np.median(d)), "scale_colmap_to_ours": float(s),
                "extent_m": float(np.linalg.norm(b.max(0) - b.min(0)))})
    g_names = [n for n in common if n in gnss]
    if len(g_names) >= 3:
        g = np.stack([gnss[n] for n in g_names])
        o = np.stack([ours[n] for n in g_names])
        out["ours_vs_gnss_rmse_m"] = float(np.sqrt(np.mean(((o - g) ** 2).sum(1))))
        c = np.stack([colmap[n] for n in g_names])
        s2, R2, t2 = similarity_transform(c, g)
        out["colmap_vs_gnss_rmse_m"] = float(np.sqrt(np.mean(((s2 * c @ R2.T + t2 - g) ** 2).sum(1))))
        s3, R3, t3 = similarity_transform(o, g)
        out["ours_refit_vs_gnss_rmse_m"] = float(np.sqrt(np.mean(((s3 * o @ R3.T + t3 - g) ** 2).sum(1))))
    return out


def bench_real(args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    for name in args.datasets:
        src = DATA / name / "images"
        if not src.is_dir():
            print(f"  {name}: {src} not found, skipped")
            rows.append({"dataset": name, "status": "missing"})
            continue
        work = Path(tempfile.mkdtemp(prefix=f"bench_ba_{name}_"))
        try:
            if args.width > 0:
                images = work / "images"
                copies = resized_copies(src, images, args.width)
                print(f"\n{name}: {len(copies)} frames resized to {args.width} px in {images}", flush=True)
                downsample = 1.0 if args.downsample is None else args.downsample
            else:
                images = src
                copies = sorted(p for p in src.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
                print(f"\n{name}: {len(copies)} original frames in {src}", flush=True)
                downsample = args.downsample
            row: dict[str, Any] = {"dataset": name, "frames": len(copies), "width_px": args.width or "original",
                                   "our_matcher_downsample": downsample, "our_backend": args.backend,
                                   "ours_stop_after": args.ours, "colmap_matching": args.colmap_matching}
            t = time.perf_counter()
            try:
                col = run_colmap(images, work, args.colmap_matching)
            except Exception as exc:  # a failed mapping is a result
                col = {"centres": {}, "total_s": time.perf_counter() - t, "message": f"{type(exc).__name__}: {exc}"}
            row["load_average_before"] = os.getloadavg()[0]
            print(f"  pycolmap: {col['total_s']:.1f} s, registered {len(col['centres'])}/{len(copies)} "
                  f"({', '.join(f'{k} {v:.1f} s' for k, v in col.get('times_s', {}).items())})", flush=True)
            ours = run_ours(images, work, downsample, args.backend, args.ours)
            print(f"  ours:     {ours['total_s']:.1f} s, adjusted {len(ours['centres'])}/{ours['frames']} frames, "
                  f"{ours['fallback_windows']} fallback windows of {ours['windows']}", flush=True)
            cmp_ = compare_centres(ours["centres"], col["centres"], ours["gnss"])
            cmp_all = compare_centres(ours["placed"], col["centres"], ours["gnss"])
            n = len(copies)
            row.update({
                "colmap": {k: v for k, v in col.items() if k != "centres"},
                "colmap_registered": len(col["centres"]),
                "colmap_unregistered": sorted(p.name for p in copies if p.name not in col["centres"]),
                "ours": {k: v for k, v in ours.items() if k not in ("centres", "gnss", "placed")},
                "ours_adjusted": len(ours["centres"]),
                "ours_placed_incl_localized": len(ours["placed"]),
                "colmap_s_per_frame": col["total_s"] / n,
                "ours_s_per_frame": ours["total_s"] / n,
                "time_ratio_colmap_over_ours": col["total_s"] / ours["total_s"],
                "time_ratio_colmap_mapping_over_ours": col.get("times_s", {}).get("incremental_mapping", float("nan"))
                / ours["total_s"],
                "colmap_cpu_s_per_frame": col.get("cpu_s", float("nan")) / n,
                "ours_cpu_s_per_frame": ours["cpu_s"] / n,
                "cpu_ratio_colmap_over_ours": col.get("cpu_s", float("nan")) / ours["cpu_s"],
                "load_average_1min": os.getloadavg()[0],
                "centres": cmp_,
                "centres_incl_localized": cmp_all,
            })
            rows.append(row)
        finally:
            if args.keep:
                print(f"  kept {work}", flush=True)
            else:
                shutil.rmtree(work, ignore_errors=True)
    frames = f"resized to {args.width} px" if args.width > 0 else "original frames, each tool at its defaults"
    ours_what = "up to BA" if args.ours == "ba" else "end to end"
    print(f"\nOurs ({ours_what}) vs pycolmap (extraction, matching, incremental mapping; {frames})")
    print(f"{'dataset':15s} {'frames':>6s} {'colmap reg':>10s} {'ours adj':>8s} {'colmap s/fr':>11s} "
          f"{'ours s/fr':>9s} {'ratio':>6s} {'map ratio':>9s} {'cpu ratio':>9s} {'C rmse m':>8s} {'C max m':>8s} "
          f"{'ours-GNSS':>9s} {'colmap-GNSS':>11s}")
    for r in rows:
        if r.get("status") == "missing":
            print(f"{r['dataset']:15s} missing")
            continue
        c = r["centres"]
        print(f"{r['dataset']:15s} {r['frames']:6d} {r['colmap_registered']:10d} {r['ours_adjusted']:8d} "
              f"{r['colmap_s_per_frame']:11.2f} {r['ours_s_per_frame']:9.2f} {r['time_ratio_colmap_over_ours']:6.2f} "
              f"{r['time_ratio_colmap_mapping_over_ours']:9.2f} {r['cpu_ratio_colmap_over_ours']:9.2f} "
              f"{c.get('rmse_m', float('nan')):8.3f} {c.get('max_m', float('nan')):8.3f} "
              f"{c.get('ours_vs_gnss_rmse_m', float('nan')):9.3f} {c.get('colmap_vs_gnss_rmse_m', float('nan')):11.3f}")
        a = r["centres_incl_localized"]
        print(f"{'':15s} incl. PnP-localized members: {a['common_frames']} frames, centre RMSE "
              f"{a.get('rmse_m', float('nan')):.3f} m, max {a.get('max_m', float('nan')):.3f} m")
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    result: dict[str, Any] = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count()},
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
    }
    from importlib.metadata import PackageNotFoundError, version

    result["versions"] = {}
    for dist in ("numpy", "scipy", "gtsam", "pycolmap", "opencv-python-headless"):
        with contextlib.suppress(PackageNotFoundError):
            result["versions"][dist] = version(dist)
    if not args.no_synthetic:
        print("Solver comparison on synthetic windows", flush=True)
        rows = bench_solvers(args)
        result["solvers"] = {"runs": rows, "summary": summarise_solvers(rows)}
    if not args.no_real:
        result["vs_colmap"] = bench_real(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1, default=float))
    tmp.replace(args.out)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
