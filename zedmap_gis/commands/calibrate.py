"""``zedmap calibrate``: self-calibrate the camera from a flight, for ``--camera`` next time.

Intrinsics guessed from EXIF (focal length and sensor size) put the principal
point at the image centre and start without distortion; the three-frame
windows then refine the radial distortion on a few views each. This command
runs the pipeline up to bundle adjustment, adjusts every window's tie-points
together with the intrinsics shared by the flight (principal point, radial
and tangential distortion; the focal length only with ``--intrinsics``
naming ``f``) and a free gauge held by the GNSS and attitude priors, and
writes ``OUT/camera.json`` (the format ``--camera`` reads) and
``OUT/calibration.json`` (what changed, reprojection errors, GNSS agreement
before and after). A calibration holds for the camera and its image size:
reuse it for every flight of that drone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ZedmapError
from ..frames.intrinsics import write_camera_file
from ..georef import GeorefObservation, estimate_similarity
from ..io.atomic import atomic_path, write_json_atomic
from ..pipeline import Runner
from ..plugins import load_registry
from ..progress import Progress
from ..stages import INTRINSIC_NAMES as ALLOWED
from ._pipeline_args import add_pipeline_args, config_from_args

DEFAULT_INTRINSICS = "cx,cy,k1,k2,k3,p1,p2"


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "calibrate",
        parents=[common],
        help="self-calibrate the camera from a flight (writes OUT/camera.json for --camera)",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
        epilog=(
            "examples:\n"
            "  zedmap calibrate flight/images -o calib\n"
            "  zedmap run next_flight/images -o out --camera calib/camera.json\n"
            "  zedmap calibrate images -o calib --intrinsics cx,cy,k1,k2\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_pipeline_args(p)
    p.add_argument("--intrinsics", default=DEFAULT_INTRINSICS,
                   help=f"intrinsics to estimate, comma separated, from {', '.join(ALLOWED)} "
                   f"(default {DEFAULT_INTRINSICS}; the focal length is badly determined over flat ground)")
    p.set_defaults(func=run, stop_after="ba")


def _gnss_agreement(poses: dict[int, Any], runner: Runner) -> dict[str, float]:
    """RMSE (metres) of the camera centres against GNSS after the georeferencing similarity."""
    georef = runner.georef
    obs = []
    for f, p in poses.items():
        a, s_a = georef.axis_prior(runner.frames[f])
        obs.append(GeorefObservation(center_model=p.C.copy(), gnss_world=runner.frames[f].position,
                                     axis_model=p.R[2].copy(), axis_prior=a, axis_sigma=s_a))
    _, st = estimate_similarity(obs, georef.sigma_xy, georef.sigma_z)
    return {k: st[k] for k in ("rmse_xy_m", "rmse_z_m") if k in st}


def calibrate_flight(
    args: argparse.Namespace, registry: Any, out: Path, refine: tuple[str, ...], progress: Progress
) -> tuple[Path, dict[str, Any]]:
    """Map ``args.images`` up to BA into ``out`` and self-calibrate; returns the camera file
    written (``out/camera.json``) and the calibration document (``out/calibration.json``).
    ``args`` are the pipeline arguments (their ``output`` and ``stop_after`` are replaced)."""
    bad = [n for n in refine if n not in ALLOWED]
    if bad or not refine:
        raise ZedmapError(f"--intrinsics: choose from {', '.join(ALLOWED)}, not {','.join(bad) or 'nothing'}")
    args = argparse.Namespace(**{**vars(args), "output": out, "stop_after": "ba"})
    cfg = config_from_args(args, registry, source="folder")
    src = registry.create("frame_source", cfg.frame_source.name, cfg.frame_source.params, None)
    paths = list(src.paths(args.images))
    runner = Runner(cfg, registry, out, progress=progress, stop_after="ba")
    runner.solver.keep_tracks()
    summary = runner.run(paths, total=sum(1 for p in paths if isinstance(p, Path)))
    windows = [w for w in summary.windows if not w.fallback]
    if not windows or runner.flight.camera is None:
        raise ZedmapError("no bundle-adjustment window succeeded: nothing to calibrate from", args.images)
    if sum(f.position is not None for f in runner.frames.values()) < 3:
        raise ZedmapError("calibration needs GNSS positions on at least three frames", args.images)
    progress.message("zedmap: adjusting every window together, with the intrinsics free")
    t = time.monotonic()
    before_cam = runner.flight.camera
    result = runner.solver.calibrate(runner.frames, refine)
    if result is None:
        raise ZedmapError("the calibration did not converge below the windows' reprojection error", args.images)
    cam = result.camera  # full resolution, as the solver's camera
    with atomic_path(out / "camera.json") as tmp:
        write_camera_file(tmp, cam)
    window_poses = {f: p for w in windows for f, p in w.poses.items()}
    doc = {
        "format": "zedmap-calibration",
        "version": 1,
        "images": str(args.images),
        "frames": len(result.poses),
        "refined": list(refine),
        "camera_before": before_cam.to_dict(),
        "camera": cam.to_dict(),
        "principal_point_shift_px": [cam.cx - before_cam.cx, cam.cy - before_cam.cy],
        "gnss_agreement_before": _gnss_agreement(window_poses, runner),
        "gnss_agreement_after": _gnss_agreement(result.poses, runner),
        "adjustment": result.stats,
        "seconds": round(time.monotonic() - t, 3),
    }
    write_json_atomic(out / "calibration.json", doc)
    return out / "camera.json", doc


def print_calibration(doc: dict[str, Any], out: Path) -> None:
    """Human summary of a calibration on stdout."""
    cam, before, adj = doc["camera"], doc["camera_before"], doc["adjustment"]
    b, a = doc["gnss_agreement_before"], doc["gnss_agreement_after"]
    print(f"zedmap calibrate: {doc['frames']} frames, reprojection "
          f"{adj['rmse_initial_px']:.3f} -> {adj['rmse_final_px']:.3f} px")
    print(f"  principal point ({before['cx']:.1f}, {before['cy']:.1f}) -> ({cam['cx']:.1f}, {cam['cy']:.1f}) px; "
          f"k1 {cam['k1']:+.4f} k2 {cam['k2']:+.4f} k3 {cam['k3']:+.4f} p1 {cam['p1']:+.5f} p2 {cam['p2']:+.5f}; "
          f"f {cam['fx']:.1f} px")
    print(f"  camera centres against GNSS: {b.get('rmse_xy_m', np.nan):.2f} -> {a.get('rmse_xy_m', np.nan):.2f} m "
          f"horizontal, {b.get('rmse_z_m', np.nan):.2f} -> {a.get('rmse_z_m', np.nan):.2f} m vertical")
    print(f"  camera file      {out / 'camera.json'}   (use: zedmap run IMAGES -o OUT --camera "
          f"{out / 'camera.json'})")
    print(f"  details          {out / 'calibration.json'}")


def run(args: argparse.Namespace, progress: Progress) -> int:
    refine = tuple(n.strip() for n in str(args.intrinsics).split(",") if n.strip())
    out = Path(args.output)
    _, doc = calibrate_flight(args, load_registry(), out, refine, progress)
    if not args.quiet:
        print_calibration(doc, out)
    return 0
