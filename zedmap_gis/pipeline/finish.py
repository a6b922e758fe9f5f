"""The end of a run: the depth maps fused again after a final adjustment, and the products written."""

from __future__ import annotations

import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..frames.reference import intrinsics_report
from ..georef import Georeferencer, Similarity
from ..georef.control import GroundControl
from ..georef.final import FinalGeoref
from ..georef.project import control_frame
from ..georef.segments import SegmentGeoref, georeference_segments, segments_of
from ..io.geojson import write_clusters_geojson
from ..model import Anchors, Cluster, Frame, LocalFrame, WindowResult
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


def move_window(w: WindowResult, sim: Similarity) -> None:
    """A window moved into another frame by ``sim`` (``x' = s R x + t``): poses, tie-points
    and anchors (depths scaled by ``s``), in place."""
    w.poses = {f: sim.apply_pose(p) for f, p in w.poses.items()}
    w.localized = {f: sim.apply_pose(p) for f, p in w.localized.items()}
    w.points = sim.apply(w.points) if len(w.points) else w.points

    def moved(a: Anchors) -> Anchors:
        return Anchors(a.frame, a.uv, a.depth * sim.s, a.sigma * sim.s, sim.apply(a.points) if len(a) else a.points)

    w.anchors = moved(w.anchors) if w.anchors is not None else None
    w.frame_anchors = {f: moved(a) for f, a in w.frame_anchors.items()}


def place_segments(records: list[dict[str, Any]], windows: list[WindowResult], sims: dict[int, Similarity | None],
                   fusion: Fusion | None) -> list[dict[str, Any]]:
    """Move every segment's windows and depth maps into the frame its similarity maps to
    (``sims``: segment -> similarity, ``None`` for a segment left out: its windows become
    fallback windows, their maps are dropped), then fuse the kept maps again; returns the
    depth records kept."""
    from ..depth import load_depth, save_depth

    for w in windows:
        if w.fallback:
            continue
        sim = sims.get(w.segment)
        if sim is None:
            w.fallback = True
            w.stats.message = f"segment {w.segment} left out (not georeferenced); {w.stats.message}"
        else:
            move_window(w, sim)
    segment_of = {w.cluster: w.segment for w in windows}
    kept = [r for r in records if sims.get(segment_of.get(r["cluster"], -1)) is not None]
    if fusion is not None:
        fusion.restart()
    for rec in sorted(kept, key=lambda r: (r["cluster"], r["frame"])):
        sim = sims[segment_of[rec["cluster"]]]
        depth = load_depth(Path(rec["path"]))
        depth.pose = sim.apply_pose(depth.pose)
        depth.depth = depth.depth * np.float32(sim.s)
        save_depth(Path(rec["path"]), depth)
        if fusion is not None:
            fusion.integrate(depth)
    return kept


def tie_segments(windows: list[WindowResult], frames: dict[int, Frame], control: GroundControl | None,
                 crs: str | None, reject_k: float, records: list[dict[str, Any]], fusion: Fusion | None,
                 georef: Georeferencer, log: Any) -> list[dict[str, Any]]:
    """The segments of a flight without GNSS (:mod:`zedmap_gis.georef.segments`), each georeferenced
    by the control points it sees and moved, with its depth maps, into the project frame; without
    control only the largest segment is kept, in its own frame. Segments that cannot be placed
    are left out (logged ``segment_left_out``). ``records`` keeps the depth maps still used, and
    ``georef`` observes the moved windows. Returns one record per segment for the report."""
    from ..products.cameras import local_poses, window_cameras

    segments = segments_of(windows)
    if control is not None:
        found = georeference_segments(
            windows, control, frames, control_frame(control.gcp, crs),
            lambda ws: local_poses(ws, Similarity(), fallback_poses=False),
            lambda ws: window_cameras(frames, ws), reject_k, log.warning)
    else:
        size = {k: sum(len(w.poses) + len(w.localized) for w in ws) for k, ws in segments.items()}
        largest = max(size, key=lambda k: size[k])
        found = [SegmentGeoref(k, [w.cluster for w in ws], size[k], Similarity() if k == largest else None,
                               reason="" if k == largest else "no ground control: only the largest segment is "
                               "kept, in its local frame") for k, ws in segments.items()]
    report = []
    for seg in found:
        report.append({"segment": seg.segment, "clusters": seg.clusters, "frames": seg.frames,
                       "georeferenced": control is not None and seg.similarity is not None, "reason": seg.reason,
                       **({"control": seg.stats["control"]} if "control" in seg.stats else {})})
        if seg.similarity is None:
            log("segment_left_out", level="warning", segment=seg.segment, clusters=seg.clusters,
                message=f"segment {seg.segment} (clusters {seg.clusters}) left out of the products: {seg.reason}")
    records[:] = place_segments(records, windows, {s.segment: s.similarity for s in found}, fusion)
    georef.observations.clear()  # the windows moved: observe them again
    for w in windows:
        if not w.fallback:
            for f, p in {**w.localized, **w.poses}.items():
                georef.observe(frames[f], p)
    return report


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
    depth_not_made: list[dict[str, Any]] = field(default_factory=list)
    segments: list[dict[str, Any]] = field(default_factory=list)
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
    products.report["intrinsics"] = intrinsics_report(outcome.frames, outcome.windows)
    shutil.rmtree(outcome.work_dir / "fusion", ignore_errors=True)  # the fuser's chunks
    timer.add("products", time.monotonic() - t)
    products.report["timings"] = timer.as_dict()
    products.report["final_adjustment"] = outcome.final_adjustment
    if outcome.depth_skipped:
        products.report["depth_skipped"] = list(outcome.depth_skipped)
    if outcome.depth_not_made:
        products.report["depth_not_made"] = list(outcome.depth_not_made)
    if outcome.segments:
        products.report["segments"] = list(outcome.segments)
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
