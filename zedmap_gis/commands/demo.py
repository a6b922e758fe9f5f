"""``zedmap demo``: simulate a small flight, map it, and check the result against the truth."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import load_config
from ..errors import ZedmapError
from ..geometry import similarity_transform
from ..io import read_raster, write_json_atomic
from ..pipeline import Runner
from ..plugins import load_registry
from ..progress import Progress


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "demo",
        parents=[common],
        help="simulate a small flight, map it and print the accuracy against ground truth",
        description=(
            "Run the whole ZeD-MAP pipeline on the built-in synthetic flight (about a dozen frames, "
            "two strips, known geometry): simulate it, map it with the default CPU stages, and "
            "compare the DSM, camera poses and marker distances with the simulator's truth."
        ),
        epilog="examples:\n  zedmap demo -o demo_out\n  zedmap demo -o demo_out --frames 20 --strips 2\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-o", "--output", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--frames", type=int, default=12, help="frames to simulate (default 12)")
    p.add_argument("--strips", type=int, default=2, help="flight strips (default 2)")
    p.add_argument("--width", type=int, default=1024, help="frame width in pixels (default 1024)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated world")
    p.add_argument("--platform", choices=("multirotor", "fixed-wing"), default="multirotor",
                   help="simulated platform: multirotor (gimballed nadir camera; default) or fixed-wing "
                        "(camera fixed to the airframe, banked turns, lower overlap; see zedmap simulate)")
    p.add_argument("--relief", type=float, default=0.0, metavar="M",
                   help="large-scale relief of the simulated ground, peak to peak in m (default 0)")
    p.add_argument("--no-camera-file", action="store_true",
                   help="map without the simulator's camera.json (intrinsics from the EXIF)")
    p.add_argument("--control", type=int, default=0, metavar="N",
                   help="use N of the simulated markers, spread over the area, as ground control points "
                        "(control.gcp); the others stay check points for the marker distances (default 0: "
                        "GNSS and gimbal attitudes alone, as in the paper)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a pipeline config value (as in zedmap run)")
    p.set_defaults(func=run)


def adjusted_centres(runner: Runner, truth: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera centres each window placed (bundle-adjusted or PnP-localized; anchors and
    fallback windows left out), georeferenced into the CRS (metres), next to the true
    centres ``truth[name]`` and the window's cluster id: arrays (N, 3), (N, 3), (N,)."""
    georef = runner.final_georef().similarity
    est, tru, cluster = [], [], []
    for w in runner.windows:
        if w.fallback:
            continue
        for f, pose in {**w.poses, **w.localized}.items():
            if f in w.fixed:
                continue
            p = georef.apply_pose(pose) if georef is not None else pose
            est.append(runner.local_frame.to_crs(p.C[None])[0])
            tru.append(np.asarray(truth[runner.frames[f].name]))
            cluster.append(w.cluster)
    return np.array(est).reshape(-1, 3), np.array(tru).reshape(-1, 3), np.array(cluster, dtype=int)


def pose_accuracy(runner: Runner, truth: dict[str, Any]) -> dict[str, Any]:
    """Camera-centre errors against the simulator's poses: after a similarity and a shift."""
    est, tru, _ = adjusted_centres(runner, truth)
    if len(est) < 3:
        return {"frames": len(est)}
    s, R, t = similarity_transform(est, tru)
    rel = np.linalg.norm(s * est @ R.T + t - tru, axis=1)
    d = est - tru
    d -= d.mean(axis=0)
    return {
        "frames": len(est),
        "relative_rmse_m": float(np.sqrt(np.mean(rel**2))),
        "absolute_rmse_xy_m": float(np.sqrt(np.mean((d[:, :2] ** 2).sum(1)))),
        "absolute_rmse_z_m": float(np.sqrt(np.mean(d[:, 2] ** 2))),
        "scale_error_percent": float(100.0 * (s - 1.0)),
    }


def run(args: argparse.Namespace, progress: Progress) -> int:
    from ..commands._pipeline_args import print_summary
    from ..config import parse_overrides
    from ..metrics import compare_dsm, dsm_quality, evaluate_markers, parse_gcp_list, perfect_dsm, read_poses
    from ..simulate import SimParams, simulate

    if args.frames < 3:
        raise ZedmapError("demo: at least 3 frames are needed")
    if args.control < 0 or args.control == 1 or args.control == 2:
        raise ZedmapError("demo: --control needs 0 (none) or at least 3 markers")
    out = Path(args.output)
    t0 = time.monotonic()
    flight_dir = out / "flight"
    make = SimParams.fixed_wing if args.platform == "fixed-wing" else SimParams
    params = make(frames=args.frames, strips=args.strips, width=args.width,
                  height=int(round(args.width * 0.75)), seed=args.seed, relief_m=args.relief,
                  write_camera_file=not args.no_camera_file).validate()
    if not args.quiet:
        print(f"zedmap demo: simulating {args.frames} {args.platform} frames ({args.strips} strips, "
              f"{params.width}x{params.height} px) into {flight_dir}", file=sys.stderr)
    sim = simulate(flight_dir, params, progress=progress)
    t_sim = time.monotonic() - t0

    registry = load_registry()
    over = parse_overrides(args.set)
    over.setdefault("input", {}).update(
        images=str(sim.images_dir), gnss=str(sim.gnss_csv) if sim.gnss_csv else None,
        camera=str(sim.camera_json) if sim.camera_json else None, markers=str(sim.gcp_list),
    )
    if args.control:
        from ..georef.control import choose_control_points

        gcp = parse_gcp_list(sim.gcp_list)
        refs = gcp.markers
        control = choose_control_points(gcp, args.control)
        if len(control) >= len(refs):
            raise ZedmapError(f"demo: --control {args.control} leaves no check point "
                              f"(the flight has {len(refs)} markers)")
        over.setdefault("control", {}).update(gcp=str(sim.gcp_list),
                                               check_points=sorted(set(refs) - set(control)))
    cfg = load_config(registry, None, over)
    run_dir = out / "map"
    runner = Runner(cfg, registry, run_dir, progress=progress)
    summary = runner.run(sorted(sim.images), total=len(sim.images))
    t_run = time.monotonic() - t0 - t_sim

    truth = {name: pose.C for name, pose in sim.poses.items()}
    result: dict[str, Any] = {
        "flight": str(flight_dir),
        "products": summary.products,
        "seconds": {"simulate": t_sim, "pipeline": t_run, "per_frame": t_run / max(len(summary.frames), 1)},
        "poses": pose_accuracy(runner, truth),
    }
    dsm_path = run_dir / "dsm.tif"
    georeferenced = runner.local_frame is not None and runner.local_frame.georeferenced
    if not georeferenced:
        result["not_georeferenced"] = ("the run is in a local frame (no GNSS): the DSM and the markers are not "
                                       "compared with the truth; give it ground control (--control N)")
    if dsm_path.exists() and sim.dsm is not None and georeferenced:
        est, ref = read_raster(dsm_path), read_raster(sim.dsm)
        result["dsm_quality"] = dsm_quality(est)
        result["dsm_vs_truth"] = compare_dsm(est, ref, align="xyz")
        result["dsm_shape_vs_truth"] = compare_dsm(est, ref, align="similarity")
        # What a flawless DSM on the same grid and cells scores in the same comparison.
        result["dsm_shape_floor"] = compare_dsm(perfect_dsm(ref, est), ref, align="similarity")
        if (run_dir / "cameras.geojson").exists():
            from .evaluate import FOOTPRINTS_AREA, footprints_area

            fp = compare_dsm(est, ref, align="none", area=footprints_area(run_dir, est.crs))
            result["dsm_completeness_in_footprints"] = {"area": FOOTPRINTS_AREA, "completeness": fp["completeness"],
                                                        "n_reference_in_area": fp["n_reference_in_area"]}
        from ..simulate.visibility import seen_completeness

        names = {f.index: f.name for f in summary.frames}
        fused = [names[r["frame"]] for r in summary.depth_maps if r["frame"] in names]
        off = result["dsm_vs_truth"]["offset"]
        result["dsm_completeness_of_seen"] = seen_completeness(est, sim, fused, (off["dx"], off["dy"]))
        result["gsd_m"] = sim.gsd
    poses_path = run_dir / "poses.json"
    if poses_path.exists() and georeferenced:
        # Markers used as ground control are left out (poses.json lists them).
        result["markers"] = evaluate_markers(parse_gcp_list(sim.gcp_list), read_poses(poses_path))
    write_json_atomic(out / "demo_accuracy.json", result)

    print_summary(summary, args.quiet)
    p = result["poses"]
    print(f"\nzedmap demo: accuracy against the simulator's ground truth (GSD {sim.gsd * 100:.1f} cm)")
    print(f"  simulation {t_sim:.1f} s, pipeline {t_run:.1f} s ({result['seconds']['per_frame']:.2f} s per frame)")
    if "relative_rmse_m" in p and "not_georeferenced" in result:
        print(f"  camera centres   {p['relative_rmse_m'] * 100:.1f} cm after similarity alignment (local frame)")
    elif "relative_rmse_m" in p:
        print(f"  camera centres   {p['relative_rmse_m'] * 100:.1f} cm after similarity alignment, "
              f"{p['absolute_rmse_xy_m']:.2f} m XY / {p['absolute_rmse_z_m']:.2f} m Z absolute "
              f"(GNSS noise 2 m / 3 m), scale error {p['scale_error_percent']:+.2f} %")
    if "not_georeferenced" in result:
        print(f"  note             {result['not_georeferenced']}")
    if "dsm_vs_truth" in result:
        c = result["dsm_vs_truth"]
        a = c["aligned"]
        off = c["offset"]
        print(f"  DSM vs truth     RMSE {a['rmse']:.3f} m, NMAD {a['nmad']:.3f} m, completeness "
              f"{c['completeness'] * 100:.1f} % (after a shift of {off['dx']:+.2f}, {off['dy']:+.2f}, "
              f"{off['dz']:+.2f} m)")
        if "dsm_completeness_in_footprints" in result:
            fpc = result["dsm_completeness_in_footprints"]["completeness"]
            print(f"  DSM completeness {c['completeness'] * 100:.1f} % of the convex hull of the valid cells, "
                  f"{fpc * 100:.1f} % of the fused depth maps' footprints")
        if "dsm_completeness_of_seen" in result:
            sc = result["dsm_completeness_of_seen"]
            print(f"                   {sc['completeness_of_seen'] * 100:.1f} % of the ground the {sc['frames']} "
                  f"fused frames see (they see {sc['seen_fraction_of_truth'] * 100:.1f} % of the simulated area)")
        sh = result["dsm_shape_vs_truth"]
        print(f"  DSM shape        RMSE {sh['aligned']['rmse']:.3f} m, NMAD {sh['aligned']['nmad']:.3f} m, "
              f"95 % within {sh['aligned']['abs_p95']:.3f} m (after removing the georeferencing: "
              f"{sh['search']['rotation_deg']:+.2f} deg, scale {sh['search']['scale']:.4f})")
        fl = result["dsm_shape_floor"]["aligned"]
        print(f"                   a flawless DSM on this grid scores RMSE {fl['rmse']:.3f} m, NMAD {fl['nmad']:.3f} m "
              f"(what the comparison itself adds; compared on the {sh['cells']}'s cells, the truth "
              f"as {sh.get('reference_surface', 'points')})")
    if "markers" in result:
        sep = result["markers"]["separations"]
        print(f"  marker distances horizontal {sep['mean_err_xy']:.3f} m ({sep['mean_rel_xy']:.2f} %), "
              f"vertical {sep['mean_err_z']:.3f} m ({sep['mean_rel_z']:.2f} %) over {sep['n_pairs']} pairs "
              f"of {sep['n_markers']} markers"
              + (f" (check points; {len(result['markers']['control'])} more were ground control)"
                 if result["markers"].get("control") else ""))
    print(f"  details          {out / 'demo_accuracy.json'}")
    return 0
