"""The end of a run: the depth maps fused again after a final adjustment, and the products written."""

from __future__ import annotations

import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..georef.final import FinalGeoref
from ..io.geojson import write_clusters_geojson
from ..model import Cluster, Frame, LocalFrame, WindowResult
from .fusion import Fusion
from .summary import StageTimer


def refuse(records: list[dict[str, Any]], windows: list[WindowResult], camera: Any, fusion: Fusion | None) -> None:
    """Move the saved depth maps to the refined poses and ``camera`` of a final adjustment
    and fuse them again (into a new volume), so that the products and the cameras agree.

    A map keeps its pixels' depths; their rays follow the refined camera and pose (a
    principal point that moves by tens of pixels turns the rays by a degree).
    """
    from ..bundle.final import with_intrinsics
    from ..depth import load_depth, save_depth

    by_cluster = {w.cluster: w for w in windows}
    if fusion is not None:
        fusion.restart()
    for rec in sorted(records, key=lambda r: (r["cluster"], r["frame"])):
        w = by_cluster.get(rec["cluster"])
        pose = None if w is None or w.fallback else w.poses.get(rec["frame"], w.localized.get(rec["frame"]))
        depth = load_depth(Path(rec["path"]))
        if pose is not None:
            depth.pose = pose
            depth.camera = with_intrinsics(depth.camera, camera)
            save_depth(Path(rec["path"]), depth)
        if fusion is not None:
            fusion.integrate(depth)


@dataclass
class RunOutcome:
    """What the products are made of at the end of a run."""

    out_dir: Path
    work_dir: Path
    frames: dict[int, Frame]
    clusters: list[Cluster]
    windows: list[WindowResult]
    local_frame: LocalFrame | None
    depth_records: list[dict[str, Any]]
    depth_skipped: list[dict[str, Any]] = field(default_factory=list)
    final_adjustment: dict[str, Any] = field(default_factory=dict)


def write_products(
    outcome: RunOutcome,
    fusion: Fusion | None,
    georef: FinalGeoref | None,
    writers: list[tuple[str, Any]],
    config: Any,
    log: Any,
    timer: StageTimer,
) -> dict[str, str]:
    """``clusters.geojson``, then, with a fuser, the products (DSM, ortho, cloud, cameras,
    report) built from the fused cloud and written by every writer; returns name -> path.
    The products are in ``georef.frame`` (the control points' frame for a flight without
    GNSS that they georeferenced).

    Writers are independent and run side by side (GDAL, LAZ compression and zlib
    release the GIL), each timed on its own. The fuser's and the cloud's chunk
    folders in ``work/`` are removed once the products hold them.
    """
    written: dict[str, str] = {}
    clusters_path = outcome.out_dir / "clusters.geojson"
    write_clusters_geojson(clusters_path, outcome.clusters, outcome.frames, outcome.local_frame)
    written["clusters"] = str(clusters_path)
    if fusion is None or georef is None:
        return written
    from ..products import build_products

    t = time.monotonic()
    fused = [fusion.finalize()]  # handed on below without a reference here
    timer.add("fusion_finalize", time.monotonic() - t)
    log("georeference", **georef.stats)
    t = time.monotonic()
    products = build_products(
        cloud=fused.pop(), georef=georef.similarity, georef_stats=georef.stats,
        depth_records=outcome.depth_records, frames=outcome.frames, windows=outcome.windows,
        clusters=outcome.clusters, local_frame=georef.frame or outcome.local_frame, config=config, log=log,
        spill_dir=outcome.work_dir,
    )
    shutil.rmtree(outcome.work_dir / "fusion", ignore_errors=True)  # the fuser's chunks
    timer.add("products", time.monotonic() - t)
    products.report["timings"] = timer.as_dict()
    products.report["final_adjustment"] = outcome.final_adjustment
    if outcome.depth_skipped:
        products.report["depth_skipped"] = list(outcome.depth_skipped)
    t = time.monotonic()

    def write(item: tuple[str, Any]) -> tuple[str, list[Path], float]:
        name, writer = item
        t0 = time.monotonic()
        paths = writer.write(products, outcome.out_dir)
        return name, paths, time.monotonic() - t0

    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="zedmap-writer") as pool:
        for name, paths, seconds in pool.map(write, writers):
            timer.add(f"write_{name}", seconds)
            for p in paths:
                written[f"{name}:{Path(p).name}"] = str(p)
    timer.add("writing", time.monotonic() - t)
    shutil.rmtree(outcome.work_dir / "cloud", ignore_errors=True)  # the cloud's chunks: in the LAZ by now
    return written
