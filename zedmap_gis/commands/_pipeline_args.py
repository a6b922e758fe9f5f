"""Options shared by ``zedmap run`` and ``zedmap watch``, and the config they build."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..config import RunConfig, load_config, parse_overrides
from ..plugins import Registry

# (flag, config section, config key, type, help)
STAGE_FLAGS = (
    ("--matcher", "matcher", "name", str, "feature matcher (see 'zedmap plugins')"),
    ("--ba", "bundle_adjuster", "name", str, "bundle-adjustment backend"),
    ("--depth", "depth_model", "name", str, "dense depth backend"),
    ("--fuser", "fuser", "name", str, "depth-map fuser"),
    ("--executor", "executor", "name", str, "executor for depth/fusion tasks"),
    ("--workers", "executor", "workers", int, "executor threads/processes"),
    ("--width", "depth", "width", int, "processing width of the depth model (pixels)"),
    ("--device", "depth", "device", str, "depth device: auto, cpu or cuda"),
    ("--depth-frames", "depth", "frames", str, "frames given a depth map: cover (default: the middle plus frames "
     "that map ground no map covers yet), middle (the paper), window or all"),
    ("--features", "matcher", "max_features", int, "features per frame"),
    ("--match-scale", "matching", "downsample", float, "scale of the image used for features (0.5 = half)"),
    ("--match-width", "matching", "max_width", int, "cap on the width of the image used for features (pixels)"),
    ("--match-min-width", "matching", "min_width", int, "floor on the width of the image used for features (pixels)"),
    ("--dsm-cell", "products", "dsm_cell", float, "DSM cell size in metres (0 = about 2 x GSD)"),
    ("--dsm-fill", "products", "dsm_fill_m", float, "interpolate DSM gaps up to about twice this wide "
     "(metres; 0 = none)"),
    ("--min-overlap", "clustering", "min_overlap", float, "footprint overlap that closes a cluster"),
    ("--max-frames", "clustering", "max_frames", int, "longest cluster in frames"),
    ("--crs", "input", "crs", str, "output CRS: auto (UTM zone of the first fix) or e.g. EPSG:32633"),
    ("--flight-height", "input", "flight_height", float, "height above ground in metres"),
    ("--gnss", "input", "gnss", str, "GNSS CSV (image, lat, lon, alt[, yaw]) overriding EXIF"),
    ("--camera", "input", "camera", str, "camera JSON (fx, fy, cx, cy, k1, k2, p1, p2, k3 in pixels)"),
    ("--markers", "input", "markers", str, "marker observations (GCP-list format) for accuracy metrics"),
    ("--gcp", "control", "gcp", str, "ground control points (GCP-list format): their surveyed coordinates "
     "fix the final georeference together with GNSS"),
    ("--check-points", "control", "check_points", lambda s: [x.strip() for x in s.split(",") if x.strip()],
     "markers of the --gcp list kept out of the fit, comma-separated (checked instead)"),
)


def add_pipeline_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", type=Path, help="folder of JPEG/TIFF frames")
    p.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    p.add_argument("-c", "--config", type=Path, help="config file (TOML, YAML or JSON)")
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
        help="override any config value, e.g. --set depth.width=512 (repeatable)",
    )
    g = p.add_argument_group("stages and their main parameters")
    for flag, _section, _key, typ, help_text in STAGE_FLAGS:
        g.add_argument(flag, type=typ, default=None, help=help_text)
    g.add_argument("--no-gnss", action="store_true", help="ignore GNSS (fixed triples, local frame)")
    g.add_argument(
        "--live", action="store_true",
        help="live windows for the lowest latency: every frame is bundle-adjusted against the frames "
             "before it (held fixed) and mapped as soon as it arrives, instead of waiting for its "
             "cluster to close (clustering.live = true; a depth map per frame, about twice the CPU time; "
             "with zedmap watch, a depth map still waiting when a newer one comes is skipped: "
             "depth.max_waiting = 1)",
    )
    g.add_argument(
        "--stop-after", choices=("clusters", "ba", "depth", "all"), default="all",
        help="end the pipeline after this stage (clusters: ingestion and clustering only)",
    )


def config_from_args(args: argparse.Namespace, registry: Registry, source: str) -> RunConfig:
    """The validated config: file, then ``--set``, then dedicated flags."""
    over: dict[str, dict[str, Any]] = parse_overrides(args.set)
    for flag, section, key, _typ, _help in STAGE_FLAGS:
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            if key in ("gnss", "camera", "markers", "gcp"):
                value = str(Path(value).resolve())
            over.setdefault(section, {})[key] = value
    if args.no_gnss:
        over.setdefault("input", {})["use_gnss"] = False
    if args.live:
        over.setdefault("clustering", {}).setdefault("live", True)
        if source == "watch":
            # Real time: a depth map that waits while a newer one comes is skipped.
            over.setdefault("depth", {}).setdefault("max_waiting", 1)
    over.setdefault("input", {})["images"] = str(Path(args.images).resolve())
    over.setdefault("frame_source", {}).setdefault("name", source)
    cfg = load_config(registry, args.config, over, stop_after=args.stop_after)
    cfg.output = str(Path(args.output).resolve())
    return cfg


def print_summary(summary: Any, quiet: bool) -> None:
    """Human summary of a finished run on stdout."""
    if quiet:
        return
    n = len(summary.frames)
    print(f"zedmap: {n} frames used, {len(summary.skipped)} skipped, "
          f"{len(summary.clusters)} clusters in {summary.seconds:.1f} s "
          f"({summary.seconds / max(n, 1):.2f} s per frame)")
    failed = [w for w in summary.windows if w.fallback]
    if summary.windows:
        rm = [w.stats.rmse_final for w in summary.windows if not w.fallback]
        if rm:
            print(f"zedmap: bundle adjustment: {len(summary.windows) - len(failed)} windows, "
                  f"reprojection RMSE {min(rm):.2f}-{max(rm):.2f} px, {len(failed)} fell back to GNSS")
    if summary.depth_skipped:
        print(f"zedmap: {len(summary.depth_skipped)} depth map(s) skipped to keep up with the stream "
              f"(depth.max_waiting; newer maps cover their ground)")
    for key, path in summary.products.items():
        print(f"  {key:<22} {path}")
