"""``zedmap simulate``: a synthetic drone flight with ground truth (see :mod:`zedmap_gis.simulate`)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from ..errors import ZedmapError
from ..progress import Progress

EPILOG = """\
examples:
  zedmap simulate sim                                 the standard flight (20 frames, 2 strips)
  zedmap simulate sim --frames 12 --width 1024 --height 768 --seed 3
  zedmap simulate sim --gnss-sigma 0.5,1 --gnss-bias 3,-2,5 --jitter 2
  zedmap simulate sim --no-gnss --exposure-sigma 0.3 --motion-blur 3
  zedmap simulate sim --platform fixed-wing --relief 30 --width 1024 --height 768
  zedmap simulate sim --platform fixed-wing --bank 40 --no-camera-file --no-focal-plane

writes OUT/images/*.JPG (EXIF + DJI-like XMP; a fixed-wing's: a compact camera's
EXIF, no XMP), OUT/gnss.csv, OUT/camera.json, OUT/gcp_list.txt and OUT/truth/
(poses.json, dsm.tif, ortho.tif, depth/*.npy, markers.csv). The same seed and
options give byte-identical files.

--platform fixed-wing flies the camera fixed to the airframe (no gimbal), with
banked turns between the strips in which frames are still taken, and starts
from the fixed-wing defaults: 30 frames, 3 strips, 80 m, overlaps 0.6 and 0.3,
attitude jitter 3,2,2 degrees, track jitter 1.5,1 m (any option overrides them).
"""


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "simulate",
        parents=[common],
        help="simulate a drone flight over a synthetic world, with ground truth",
        description=(
            "Generate a 2.5D world (terrain, buildings, trees, roads, markers) in a projected "
            "CRS, fly a serpentine survey over it and ray cast every frame through a pinhole "
            "camera with lens distortion. Frames and side files are written exactly as the "
            "ingestion reads a real flight; the true poses, DSM, ortho, depth maps and markers "
            "go to OUT/truth."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="output folder (created if needed)")
    g = p.add_argument_group("flight")
    g.add_argument("--platform", choices=("multirotor", "fixed-wing"),
                   help="multirotor (gimballed nadir camera; default) or fixed-wing (see below)")
    g.add_argument("--frames", metavar="N", help="number of frames (default 20)")
    g.add_argument("--strips", metavar="S", help="number of strips, flown as a serpentine (default 2)")
    g.add_argument("--altitude", metavar="M", help="height above the take-off ground, m (default 60)")
    g.add_argument("--forward-overlap", metavar="F", help="overlap along a strip, 0-0.95 (default 0.8)")
    g.add_argument("--side-overlap", metavar="F", help="overlap between strips, 0-0.95 (default 0.6)")
    g.add_argument("--heading", metavar="DEG", help="heading of the first strip, degrees from north (0)")
    g.add_argument("--frame-interval", metavar="S", help="seconds between frames (default 2)")
    g.add_argument("--start-time", metavar="ISO", help="capture time of the first frame (ISO 8601)")
    g.add_argument(
        "--jitter", metavar="R,P,Y",
        help="one-sigma attitude jitter in degrees: one value, or roll,pitch,yaw (default 1)",
    )
    g.add_argument("--position-jitter", metavar="H,V", help="one-sigma true track deviation, m (0.5,0.3)")
    g.add_argument("--speed", metavar="M/S", help="fixed-wing: ground speed in m/s (12)")
    g.add_argument("--bank", metavar="DEG", help="fixed-wing: bank angle of the turns, degrees (35)")
    g.add_argument("--body-pitch", metavar="DEG", help="fixed-wing: nose-up pitch in level flight (3)")
    g = p.add_argument_group("GNSS and IMU")
    g.add_argument("--gnss-sigma", metavar="H,V", help="GNSS noise, horizontal,vertical sigma in m (2,3)")
    g.add_argument("--gnss-bias", metavar="E,N,U", help="constant GNSS error in m (default 0,0,0)")
    g.add_argument("--no-gnss", action="store_true", help="write no GPS EXIF and no gnss.csv")
    g.add_argument("--imu-sigma", metavar="DEG", help="noise of the reported gimbal angles (0.2)")
    g = p.add_argument_group("camera and image")
    g.add_argument("--width", metavar="PX", help="frame width in pixels (default 2000)")
    g.add_argument("--height", metavar="PX", help="frame height in pixels (default 1500)")
    g.add_argument("--focal-35mm", metavar="MM", help="focal length in 35 mm terms (default 24)")
    g.add_argument(
        "--distortion", metavar="K1,K2,P1,P2,K3",
        help="Brown distortion (default -0.015,0.004,0,0,0); fewer values pad with zeros",
    )
    g.add_argument("--no-distortion", action="store_true", help="an ideal pinhole camera")
    g.add_argument("--principal-offset", metavar="DU,DV", help="principal point offset in px (0,0)")
    g.add_argument("--exposure-sigma", metavar="EV", help="per-frame exposure change, EV sigma (0)")
    g.add_argument("--motion-blur", metavar="PX", help="motion blur length in pixels (0)")
    g.add_argument("--noise", metavar="DN", help="sensor noise sigma, 8-bit levels (1)")
    g.add_argument("--jpeg-quality", metavar="Q", help="JPEG quality 1-100 (92)")
    g.add_argument("--supersample", metavar="S", help="rays per pixel along each axis, 1-4 (1)")
    g.add_argument("--exif", choices=("auto", "dji", "compact"),
                   help="EXIF style: dji (35 mm focal length, DJI XMP), compact (focal length in mm "
                        "and focal-plane resolution, no XMP); auto: dji, compact for a fixed-wing")
    g.add_argument("--no-focal-plane", action="store_true",
                   help="compact EXIF without FocalPlaneXResolution (sensor width from a database)")
    g = p.add_argument_group("scene")
    g.add_argument("--crs", metavar="CRS", help="projected CRS of the world (default EPSG:32633)")
    g.add_argument("--lat", metavar="DEG", help="latitude of the scene centre (47.07)")
    g.add_argument("--lon", metavar="DEG", help="longitude of the scene centre (15.44)")
    g.add_argument("--base-elevation", metavar="M", help="mean terrain elevation above sea level (350)")
    g.add_argument("--relief", metavar="M",
                   help="large-scale relief over the flight area, peak to peak in m: a slope and "
                        "hills (default 0)")
    g.add_argument("--relief-slope", metavar="F", help="share of the relief in the slope, 0-1 (0.5)")
    g.add_argument("--rolling", metavar="M", help="rolling terrain, peak to peak in m (6)")
    g.add_argument("--buildings", metavar="PER_HA", help="buildings per hectare (9)")
    g.add_argument("--building-height", metavar="LO,HI", help="building heights in m (3,25)")
    g.add_argument("--trees", metavar="PER_HA", help="trees per hectare (40)")
    g.add_argument("--markers", metavar="N", help="number of checker markers (12)")
    g.add_argument("--resolution", metavar="M",
                   help="cell of the world and truth rasters (GSD/2; fixed-wing 3/4 GSD)")
    g.add_argument("--view-limit", metavar="DEG",
                   help="off-nadir angle the detailed world covers; beyond it bare ground (fixed-wing 45)")
    g.add_argument("--seed", metavar="K", help="random seed (default 0)")
    g = p.add_argument_group("outputs")
    g.add_argument("--no-depth", action="store_true", help="skip the per-frame truth depth maps")
    g.add_argument("--no-truth-rasters", action="store_true", help="skip truth/dsm.tif and ortho.tif")
    g.add_argument("--no-camera-file", action="store_true",
                   help="write no camera.json (intrinsics from the EXIF only)")
    g.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)


def _number(text: str, name: str, kind: type = float) -> Any:
    try:
        value = kind(text)
    except (TypeError, ValueError):
        what = "an integer" if kind is int else "a number"
        raise ZedmapError(f"simulate: --{name} must be {what}, not {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise ZedmapError(f"simulate: --{name} must be finite, not {text!r}")
    return value


def _numbers(text: str, name: str, counts: tuple[int, ...], pad: int | None = None) -> tuple:
    parts = [s for s in text.replace(";", ",").split(",") if s.strip() != ""]
    values = [_number(s.strip(), name) for s in parts]
    if pad is not None and 0 < len(values) <= pad:
        values = values + [0.0] * (pad - len(values))
    if len(values) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise ZedmapError(
            f"simulate: --{name} takes {want} comma-separated numbers, got {text!r}"
        )
    return tuple(values)


def build_params(args: argparse.Namespace) -> Any:
    """:class:`~zedmap_gis.simulate.SimParams` from parsed CLI arguments (validated)."""
    from ..simulate import SimParams
    from ..simulate.params import FIXED_WING_DEFAULTS

    kw: dict[str, Any] = {}
    ints = {"frames": "frames", "strips": "strips", "width": "width", "height": "height",
            "seed": "seed", "markers": "markers", "jpeg_quality": "jpeg_quality",
            "supersample": "supersample"}
    floats = {"altitude": "altitude_m", "forward_overlap": "forward_overlap",
              "side_overlap": "side_overlap", "heading": "heading_deg",
              "frame_interval": "frame_interval_s", "imu_sigma": "imu_sigma_deg",
              "focal_35mm": "focal_35mm", "exposure_sigma": "exposure_sigma_ev",
              "motion_blur": "motion_blur_px", "noise": "noise_sigma", "lat": "center_lat",
              "lon": "center_lon", "base_elevation": "base_elevation_m",
              "rolling": "terrain_relief_m", "relief": "relief_m",
              "relief_slope": "relief_slope", "speed": "speed_mps", "bank": "bank_deg",
              "body_pitch": "body_pitch_deg", "view_limit": "view_limit_deg",
              "buildings": "buildings_per_ha", "trees": "trees_per_ha",
              "resolution": "scene_resolution_m"}
    for arg, field in ints.items():
        v = getattr(args, arg)
        if v is not None:
            kw[field] = _number(v, arg.replace("_", "-"), int)
    for arg, field in floats.items():
        v = getattr(args, arg)
        if v is not None:
            kw[field] = _number(v, arg.replace("_", "-"))
    if args.jitter is not None:
        j = _numbers(args.jitter, "jitter", (1, 3))
        kw["attitude_jitter_deg"] = j * 3 if len(j) == 1 else j
    if args.position_jitter is not None:
        kw["position_jitter_m"] = _numbers(args.position_jitter, "position-jitter", (2,))
    if args.building_height is not None:
        kw["building_height_m"] = _numbers(args.building_height, "building-height", (2,))
    if args.gnss_sigma is not None:
        kw["gnss_sigma_m"] = _numbers(args.gnss_sigma, "gnss-sigma", (2,))
    if args.gnss_bias is not None:
        kw["gnss_bias_m"] = _numbers(args.gnss_bias, "gnss-bias", (3,))
    if args.distortion is not None and args.no_distortion:
        raise ZedmapError("simulate: give --distortion or --no-distortion, not both")
    if args.distortion is not None:
        kw["distortion"] = _numbers(args.distortion, "distortion", (5,), pad=5)
    if args.no_distortion:
        kw["distortion"] = (0.0, 0.0, 0.0, 0.0, 0.0)
    if args.principal_offset is not None:
        kw["principal_offset_px"] = _numbers(args.principal_offset, "principal-offset", (2,))
    if args.crs is not None:
        kw["crs"] = args.crs
    if args.start_time is not None:
        kw["start_time"] = args.start_time
    if args.no_gnss:
        kw["gnss"] = False
    if args.no_depth:
        kw["write_depth"] = False
    if args.no_truth_rasters:
        kw["write_truth_rasters"] = False
    if args.no_camera_file:
        kw["write_camera_file"] = False
    if args.exif is not None:
        kw["exif_style"] = args.exif
    if args.no_focal_plane:
        kw["focal_plane_exif"] = False
    if args.platform == "fixed-wing":
        kw = {**FIXED_WING_DEFAULTS, **kw}
    return SimParams(**kw).validate()


def run(args: argparse.Namespace, progress: Progress) -> int:
    from ..simulate import simulate

    params = build_params(args)
    result = simulate(args.out, params, progress)
    summary = {
        "out": str(result.out_dir),
        "frames": len(result.images),
        "size": [result.camera.width, result.camera.height],
        "crs": result.crs,
        "gsd_m": result.gsd,
        "truth_cell_m": result.cell,
        "gnss_csv": str(result.gnss_csv) if result.gnss_csv else None,
        "platform": params.platform,
        "camera": str(result.camera_json) if result.camera_json else None,
        "gcp_list": str(result.gcp_list),
        "markers": len(result.markers),
        "marker_sightings": len(result.observations),
        "truth": str(result.truth_dir),
        "seconds": round(result.timings.get("total_s", 0.0), 2),
    }
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    elif not args.quiet:
        print(
            f"simulated {summary['frames']} {params.platform} frames of "
            f"{result.camera.width}x{result.camera.height} "
            f"(GSD {100 * result.gsd:.1f} cm) in {result.crs} -> {result.out_dir} "
            f"({summary['markers']} markers, {summary['marker_sightings']} sightings; "
            f"truth in {result.truth_dir.name}/, {summary['seconds']} s)"
        )
    return 0
