"""``zedmap run``: map a folder of drone images (a batch is a stream that ends)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..pipeline import Runner
from ..plugins import load_registry
from ..progress import Progress
from ._pipeline_args import add_pipeline_args, config_from_args, print_summary


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "run",
        parents=[common],
        help="map a folder of drone images (DSM, true ortho, point cloud)",
        description=(
            "Process a folder of overlapping drone images as a stream, in capture-time order: "
            "overlap-aware clusters, three-view bundle adjustment with pose anchors, dense depth, "
            "TSDF fusion, then DSM / ortho (COG), point cloud (LAZ), cameras, report."
        ),
        epilog=(
            "examples:\n"
            "  zedmap run flight/images -o out\n"
            "  zedmap run images -o out --gnss gnss.csv --camera camera.json --width 1024\n"
            "  zedmap run images -o out --stop-after clusters      # footprints and clusters only\n"
            "  zedmap run images -o out --self-calibrate          # calibrate the camera first, then map\n"
            "  zedmap run images -o out -c my_config.toml --set matcher.name=sift\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_pipeline_args(p)
    p.add_argument("--self-calibrate", action="store_true",
                   help="first calibrate the camera from this flight (as 'zedmap calibrate', into OUT/calibration/), "
                   "then map with it: about 1.6 x the time; for a drone without a camera file yet")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, progress: Progress) -> int:
    registry = load_registry()
    if args.self_calibrate:
        from .calibrate import DEFAULT_INTRINSICS, calibrate_flight, print_calibration

        calib = Path(args.output) / "calibration"
        refine = tuple(DEFAULT_INTRINSICS.split(","))
        camera, doc = calibrate_flight(args, registry, calib, refine, progress)
        if not args.quiet:
            print_calibration(doc, calib)
        args.camera = str(camera)
    cfg = config_from_args(args, registry, source="folder")
    src_cfg = cfg.frame_source
    source = registry.create("frame_source", src_cfg.name, src_cfg.params, None)
    paths = list(source.paths(args.images))  # errors on an empty folder before any output
    runner = Runner(cfg, registry, args.output, progress=progress, stop_after=args.stop_after)
    summary = runner.run(paths, total=sum(1 for p in paths if isinstance(p, Path)))
    print_summary(summary, args.quiet)
    return 0
