"""Diagnosis: does one global bundle adjustment after the run remove the block's bending?

The pipeline adjusts three-frame windows chained by fixed pose anchors (the
paper's method). This script runs the pipeline up to BA on a flight, keeps
every window's tie-points (``WindowSolver.track_log``), merges the points
that share an observation (:func:`zedmap_gis.bundle.final.merge_tracks`), and
solves one BA over every adjusted frame, with a free gauge, with GNSS priors (``gnss_sigma_xy`` /
``gnss_sigma_z``, metres) and attitude priors (gimbal, or nadir with
``--nadir-sigma`` degrees) on all of them, for each choice of shared
intrinsics to refine. It reports, before and after, in the georeferenced
frame (a similarity fitted to GNSS as the pipeline does):

* the camera-axis tilt gradient (degrees of optical-axis tilt per 100 m of
  camera position, along x and y): a block bent into a dome makes the
  outer cameras look inward; a flat block with a gimbal camera gives ~0;
* the largest camera tilt from nadir (degrees);
* with ``--reference`` (a LAZ of the same site), the tie-points' heights
  against the reference's (median of the 8 nearest reference points within
  0.3 m): median offset, NMAD, and the tilt of a plane fitted to the
  differences (metres, degrees).

Writes ``benchmarks/results/global_ba_<dataset>.json`` and prints a table.
Only the poses and tie-points are compared: the products are not rebuilt.
``--dsm OUT`` also measures the shape of a finished run's ``OUT/dsm.tif``:
the tilt of a plane fitted to its ground (the 5th percentile of each 8 m
block) and the NMAD left by a plane and by a quadratic (a flat field gives
about 0 for both); with ``--reference``, the DSM minus a DSM of the reference
on the same grid (max rule), after removing its median, a plane and a quadratic.

Usage::

    python benchmarks/bench_global_ba.py ../shared/data/brighton_beach/images \\
        --reference ../shared/data/brighton_beach/reference_model.laz
    python benchmarks/bench_global_ba.py ../shared/data/toledo/images
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from zedmap_gis.bundle.final import merge_tracks  # noqa: E402
from zedmap_gis.bundle.flight_adjust import flight_priors  # noqa: E402
from zedmap_gis.cli import build_parser  # noqa: E402
from zedmap_gis.commands._pipeline_args import config_from_args  # noqa: E402
from zedmap_gis.georef import GeorefObservation, estimate_similarity, prior_axis  # noqa: E402
from zedmap_gis.metrics import NMAD_FACTOR  # noqa: E402
from zedmap_gis.model import Pose  # noqa: E402
from zedmap_gis.pipeline import Runner  # noqa: E402
from zedmap_gis.plugins import load_registry  # noqa: E402
from zedmap_gis.stages import BAProblem  # noqa: E402


def georeference(poses: dict[int, Pose], frames: dict, params: Any) -> Any:
    obs = []
    for f, p in poses.items():
        a, sa = prior_axis(frames[f], params.gimbal_sigma_deg, params.nadir_sigma_deg)
        obs.append(GeorefObservation(center_model=p.C.copy(), gnss_world=frames[f].position,
                                     axis_model=p.R[2].copy(), axis_prior=a, axis_sigma=sa))
    return estimate_similarity(obs, params.gnss_sigma_xy, params.gnss_sigma_z)


def bending(poses: dict[int, Pose], frames: dict, params: Any) -> tuple[Any, dict[str, float]]:
    sim, st = georeference(poses, frames, params)
    ids = sorted(poses)
    C = np.array([sim.apply(poses[f].C[None])[0] for f in ids])
    ax = np.array([sim.apply_pose(poses[f]).R[2] for f in ids])
    X = C[:, :2] - C[:, :2].mean(0)
    A = np.c_[X, np.ones(len(X))]
    gx = np.linalg.lstsq(A, np.degrees(np.arcsin(ax[:, 0])), rcond=None)[0]
    gy = np.linalg.lstsq(A, np.degrees(np.arcsin(ax[:, 1])), rcond=None)[0]
    return sim, {
        "axis_gradient_x_deg_per_100m": float(100 * gx[0]),
        "axis_gradient_y_deg_per_100m": float(100 * gy[1]),
        "max_tilt_deg": float(np.degrees(np.arccos(np.clip(-ax[:, 2], -1, 1))).max()),
        "georef_rotation_deg": float(st["rotation_deg"]),
        "gnss_rmse_xy_m": float(st["rmse_xy_m"]),
        "gnss_rmse_z_m": float(st["rmse_z_m"]),
    }


def against_reference(points_world: np.ndarray, ref: np.ndarray, tree: Any) -> dict[str, float]:
    d, i = tree.query(points_world[:, :2], k=8, distance_upper_bound=0.3)
    ok = np.isfinite(d).all(1)
    dz = points_world[ok, 2] - np.median(ref[i[ok], 2], axis=1)
    med = float(np.median(dz))
    nmad = float(NMAD_FACTOR * np.median(np.abs(dz - med)))
    X = points_world[ok, :2] - points_world[ok, :2].mean(0)
    A = np.c_[X, np.ones(len(X))]
    keep = np.abs(dz - med) < 3 * nmad
    c = np.linalg.lstsq(A[keep], dz[keep], rcond=None)[0]
    return {"points": int(ok.sum()), "median_dz_m": med, "nmad_m": nmad,
            "plane_tilt_deg": float(np.degrees(np.arctan(np.hypot(c[0], c[1]))))}


def _nmad(v: np.ndarray) -> float:
    return float(NMAD_FACTOR * np.median(np.abs(v - np.median(v))))


def _fits(xy: np.ndarray, z: np.ndarray) -> dict[str, float]:
    """Plane and quadratic fits of ``z`` over ``xy`` (metres): tilt, residual NMADs, curvatures."""
    X = xy - xy.mean(0)
    A1 = np.c_[X, np.ones(len(X))]
    A2 = np.c_[A1, X[:, 0] ** 2, X[:, 1] ** 2, X[:, 0] * X[:, 1]]
    c1 = np.linalg.lstsq(A1, z, rcond=None)[0]
    c2 = np.linalg.lstsq(A2, z, rcond=None)[0]
    return {"plane_tilt_deg": float(np.degrees(np.arctan(np.hypot(c1[0], c1[1])))),
            "nmad_after_plane_m": _nmad(z - A1 @ c1), "nmad_after_quadratic_m": _nmad(z - A2 @ c2),
            "curvature_xx_m_per_100m2": float(c2[3] * 1e4), "curvature_yy_m_per_100m2": float(c2[4] * 1e4)}


def dsm_shape(dsm_path: Path, reference: np.ndarray | None) -> dict[str, Any]:
    """Ground shape of a DSM and, with a reference cloud (N, 3), its difference to it."""
    import rasterio

    with rasterio.open(dsm_path) as r:
        dsm = r.read(1, masked=True)
        T = r.transform
    H, W = dsm.shape
    b = max(4, int(round(8.0 / abs(T.a))))
    ground = []
    for i in range(0, H - b, b):
        for j in range(0, W - b, b):
            blk = dsm[i:i + b, j:j + b].compressed()
            if len(blk) > 0.5 * b * b:
                x, y = T * (j + b / 2, i + b / 2)
                ground.append((x, y, np.percentile(blk, 5)))
    g = np.array(ground)
    out: dict[str, Any] = {"ground_blocks": len(g), "ground": _fits(g[:, :2], g[:, 2])}
    if reference is not None:
        col, row = ~T * (reference[:, 0], reference[:, 1])
        col, row = np.floor(col).astype(int), np.floor(row).astype(int)
        ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        ref = np.full((H, W), -np.inf)
        np.maximum.at(ref, (row[ok], col[ok]), reference[ok, 2])
        diff = dsm.filled(np.nan) - np.where(np.isfinite(ref), ref, np.nan)
        m = np.isfinite(diff)
        yy, xx = np.nonzero(m)
        wx, wy = T * (xx + 0.5, yy + 0.5)
        d = diff[m]
        keep = np.abs(d - np.median(d)) < 3.0
        out["vs_reference"] = {"cells": int(m.sum()), "median_m": float(np.median(d)), "nmad_m": _nmad(d),
                               **_fits(np.c_[wx, wy][keep], d[keep])}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("images", type=Path)
    ap.add_argument("--reference", type=Path, default=None, help="reference LAZ of the site")
    ap.add_argument("--refine", default=",k1+k2,f+k1+k2",
                    help="comma-separated intrinsics choices ('' = none; '+' joins names)")
    ap.add_argument("--nadir-sigma", type=float, default=None, help="degrees (default: the pipeline's)")
    ap.add_argument("--dsm", type=Path, default=None, help="a finished run's output folder: its DSM's shape")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args()

    out = Path(tempfile.mkdtemp(prefix="zedmap_gba_"))
    cli = build_parser().parse_args(["run", str(args.images), "-o", str(out), "--progress", "none", "-q",
                                     "--stop-after", "ba"])
    reg = load_registry()
    cfg = config_from_args(cli, reg, source="folder")
    src = reg.create("frame_source", cfg.frame_source.name, cfg.frame_source.params, None)
    paths = list(src.paths(args.images))
    runner = Runner(cfg, reg, out, stop_after="ba")
    runner.solver.keep_tracks()
    runner.run(paths, total=len(paths))
    track_log = runner.solver.chain.track_log
    frames, params, cam = runner.frames, runner.config.bundle, runner.flight.camera
    georef = copy.copy(runner.georef)
    if args.nadir_sigma is not None:
        params = dataclasses.replace(params, nadir_sigma_deg=args.nadir_sigma)
        georef.nadir_sigma_deg = args.nadir_sigma
    pts0, of, op, ouv, poses0 = merge_tracks(track_log)
    s = track_log[-1].scale[0]
    cam_m = dataclasses.replace(cam, width=int(round(cam.width * s)), height=int(round(cam.height * s)),
                                fx=cam.fx * s, fy=cam.fy * s, cx=(cam.cx + 0.5) * s - 0.5, cy=(cam.cy + 0.5) * s - 0.5)
    priors, axis_priors = flight_priors(frames, track_log, georef, params)

    ref = tree = None
    if args.reference is not None:
        import laspy
        from scipy.spatial import cKDTree

        las = laspy.read(str(args.reference))
        ref = np.c_[las.x, las.y, las.z]
        tree = cKDTree(ref[:, :2])
    origin = np.asarray(runner.local_frame.origin, dtype=float)

    rows = []
    sim, row = bending(poses0, frames, params)
    row.update(variant="windows (the pipeline)", focal_px=cam.fx, k1=cam.k1, k2=cam.k2, k3=cam.k3, p1=cam.p1,
               p2=cam.p2, cx_px=cam.cx, cy_px=cam.cy, seconds=0.0)
    if tree is not None:
        row["reference"] = against_reference(sim.apply(pts0) + origin, ref, tree)
    rows.append(row)
    for choice in args.refine.split(","):
        refine = tuple(x for x in choice.split("+") if x)
        problem = BAProblem(camera=cam_m, poses=dict(poses0), fixed=set(), priors=priors, points=pts0.copy(),
                            obs_frame=of, obs_point=op, obs_uv=(ouv + 0.5) * s - 0.5, huber_px=params.huber_px,
                            max_iterations=params.max_iterations, refine_intrinsics=refine,
                            axis_priors=axis_priors)
        t = time.perf_counter()
        sol = runner.solver.backend.solve(problem)
        sim, row = bending(sol.poses, frames, params)
        row.update(variant=f"global BA, refine {'+'.join(refine) or 'nothing'}", focal_px=sol.camera.fx / s,
                   k1=sol.camera.k1, k2=sol.camera.k2, k3=sol.camera.k3, p1=sol.camera.p1, p2=sol.camera.p2,
                   cx_px=(sol.camera.cx + 0.5) / s - 0.5, cy_px=(sol.camera.cy + 0.5) / s - 0.5,
                   seconds=time.perf_counter() - t,
                   rmse_px=[sol.rmse_initial, sol.rmse_final], converged=bool(sol.converged))
        if tree is not None:
            row["reference"] = against_reference(sim.apply(sol.points) + origin, ref, tree)
        rows.append(row)

    name = args.images.parent.name if args.images.name == "images" else args.images.name
    doc = {"dataset": name, "frames": len(poses0), "points": len(pts0), "observations": len(of), "rows": rows}
    if args.dsm is not None:
        doc["dsm"] = dsm_shape(args.dsm / "dsm.tif", ref)
        gr = doc["dsm"]["ground"]
        print(f"{args.dsm / 'dsm.tif'}: ground plane tilt {gr['plane_tilt_deg']:.2f} deg, NMAD after a plane "
              f"{gr['nmad_after_plane_m']:.2f} m, after a quadratic {gr['nmad_after_quadratic_m']:.2f} m, "
              f"curvature xx / yy {gr['curvature_xx_m_per_100m2']:.2f} / {gr['curvature_yy_m_per_100m2']:.2f} "
              "m per (100 m)^2")
        vr = doc["dsm"].get("vs_reference")
        if vr:
            print(f"  minus the reference's DSM ({vr['cells']} cells): median {vr['median_m']:.2f} m, NMAD "
                  f"{vr['nmad_m']:.3f} m, after a plane {vr['nmad_after_plane_m']:.3f} m (tilt "
                  f"{vr['plane_tilt_deg']:.2f} deg), after a quadratic {vr['nmad_after_quadratic_m']:.3f} m")
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"global_ba_{name}.json").write_text(json.dumps(doc, indent=1, default=float))
    print(f"{name}: {len(poses0)} adjusted frames, {len(pts0)} merged tie-points, {len(of)} observations")
    print("| variant | focal px | principal point px | k1 | axis gradient x / y deg per 100 m | max tilt deg "
          "| GNSS rmse xy / z m |"
          " vs reference: median dz / NMAD m, plane tilt deg | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rf = r.get("reference")
        ref_txt = f"{rf['median_dz_m']:.2f} / {rf['nmad_m']:.3f}, {rf['plane_tilt_deg']:.2f}" if rf else ""
        print(f"| {r['variant']} | {r['focal_px']:.1f} | {r['cx_px']:.1f}, {r['cy_px']:.1f} | {r['k1']:.4f} | "
              f"{r['axis_gradient_x_deg_per_100m']:.2f} / {r['axis_gradient_y_deg_per_100m']:.2f} | "
              f"{r['max_tilt_deg']:.2f} | {r['gnss_rmse_xy_m']:.2f} / {r['gnss_rmse_z_m']:.2f} | {ref_txt} | "
              f"{r['seconds']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
