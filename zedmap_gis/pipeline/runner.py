"""The incremental runner: one code path from a frame stream to products.

Frames are fed one at a time (:meth:`Runner.feed`); a batch run is a stream
that ends (:meth:`Runner.run`). Each frame is ingested, placed in the project
frame and clustered; each closed cluster is bundle-adjusted at once (windows
are sequential: a window needs the previous window's pose anchors) and its
depth maps go to the executor, which fuses them. :meth:`Runner.finish` closes
the last cluster, waits for the depth maps, adjusts the flight, georeferences
it and writes the products.

Stages are created by name from the plugin registry; the runner never imports
a backend.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..bundle import WindowSolver
from ..bundle.bootstrap import estimate_ground
from ..clustering import Clusterer
from ..config import RunConfig
from ..errors import ZedmapError
from ..flight import FlightState
from ..georef import Georeferencer, Similarity
from ..georef.control import GroundControl, load_ground_control
from ..georef.final import FinalGeoref, final_georeference
from ..georef.segments import segments_of
from ..io.atomic import write_json_atomic
from ..io.geojson import write_clusters_geojson
from ..matching import FeatureStore
from ..model import Cluster, Frame, LocalFrame, WindowResult
from ..plugins import Registry
from ..progress import Progress, silent
from ..runlog import RunLog
from ..stages import StageContext, StreamPause
from .finish import RunOutcome, refuse, tie_segments, write_products
from .fusion import Fusion
from .implementations import Implementations
from .ingest import Ingest
from .previews import LivePreviews
from .scheduler import DepthModelRef, DepthScheduler
from .summary import RunSummary, StageTimer

STOP_POINTS = ("clusters", "ba", "depth", "all")


class Runner:
    """Feeds frames through clustering, BA, depth and fusion, then writes products.

    ``stop_after`` ends the pipeline early: ``"clusters"`` (ingestion and
    clustering only: ``clusters.geojson``), ``"ba"`` (poses and anchors),
    ``"depth"`` (depth maps, no fusion), ``"all"``. The stages' state lives in
    named objects: :attr:`flight`, :attr:`ingest`, :attr:`clusterer`,
    :attr:`solver`, :attr:`georef`, :attr:`scheduler`, :attr:`previews`.
    ``previews.enabled`` (``zedmap watch``) rewrites live DSM/ortho previews;
    ``prefetch_features`` extracts each frame's features in the background
    as it arrives (worth it when frames trickle in).
    """

    def __init__(self, config: RunConfig, registry: Registry, out_dir: str | Path,
                 progress: Progress | None = None, stop_after: str = "all") -> None:
        if stop_after not in STOP_POINTS:
            raise ZedmapError(f"stop_after must be one of {', '.join(STOP_POINTS)}")
        self.config, self.registry, self.stop_after = config, registry, stop_after
        self.progress = progress or silent()
        self.t0 = time.monotonic()
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ZedmapError("output path exists and is not a folder", self.out_dir)
        self.work_dir = self.out_dir / "work"
        self.work_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.out_dir / "run_log.jsonl"
        log_path.unlink(missing_ok=True)
        self.log = RunLog(log_path)
        self.timer = StageTimer()
        config.save(self.out_dir / "used_config.json")
        self.log("run_started", config=config.to_dict(), stop_after=stop_after, wall_time=time.time())
        for message in config.deprecations:
            self.log("config_deprecated", level="warning", message=f"config: {message}")

        self.flight = FlightState(flight_height=config.input.flight_height)
        self.ingest = Ingest(config.input, self.flight, self.log, self.progress)
        ctl = config.control
        self.control: GroundControl | None = (
            load_ground_control(ctl.gcp, ctl.check_points, ctl.sigma_xy, ctl.sigma_z) if ctl.gcp else None)
        self.context = StageContext(out_dir=self.out_dir, log=self.log, config=config.to_dict())
        self.stages = Implementations.create(config, registry, self.context, stop_after)
        self.clusters: list[Cluster] = []
        self.windows: list[WindowResult] = []
        self.clusterer = Clusterer(self.flight, min_overlap=config.clustering.min_overlap,
                                   mode=config.clustering.mode if config.input.use_gnss else "triples",
                                   max_frames=config.clustering.max_frames,
                                   hold_for_tail=config.clustering.hold_for_tail, live=config.clustering.live)
        self.features = FeatureStore(self.stages.matcher, config.matching)
        self.georef = Georeferencer.from_config(config.bundle)
        self.solver = WindowSolver(self.features, self.stages.matcher, self.stages.bundle_adjuster,
                                   config.bundle_adjuster.name, config.bundle, self.georef, self.flight,
                                   self.log, self.timer.add, self.work_dir)
        self.fusion = Fusion(self.stages.new_fuser) if stop_after == "all" else None
        depth = DepthModelRef(config.depth_model.name, config.depth_model.params, self.stages.depth_model,
                              self.stages.depth_devices())
        self.scheduler = DepthScheduler(
            self.stages.executor, depth, config.depth, self.ingest.frames, self.fusion, self.work_dir,
            self.log, self.timer, self.progress, on_fused=lambda: self.previews.maybe_write(),
            georef=lambda: self.georef.similarity)
        self.previews = LivePreviews(self.out_dir, self.fusion, self.scheduler.counts, lambda: self.georef.similarity,
                                     lambda: self.local_frame, config, self.log, self.timer)
        self.prefetch_features = False
        self._final_stats: dict[str, Any] = {"status": "off"}
        self._segments: list[dict[str, Any]] = []  # segments of a flight without GNSS (see _tie_segments)
        self._georef: FinalGeoref | None = None
        self._finished = False

    # ------------------------------------------------------------------
    @property
    def frames(self) -> dict[int, Frame]:
        """The frames used so far, by stream index."""
        return self.ingest.frames

    @property
    def skipped(self) -> list[dict[str, str]]:
        return self.ingest.skipped

    @property
    def local_frame(self) -> LocalFrame | None:
        """The project frame (set by the first frame; by ground control for a flight without GNSS)."""
        if self._georef is not None and self._georef.frame is not None:
            return self._georef.frame
        return self.ingest.local_frame

    # ------------------------------------------------------------------
    def feed(self, path: str | Path, arrived: float | None = None) -> list[Cluster]:
        """Process one more frame; returns the clusters it closed (already processed).

        ``arrived``: when the frame appeared (``time.monotonic()`` seconds; a live
        source's arrival time), which lets ``depth.max_waiting`` tell a stream the
        run is behind from a backlog of frames that were all there already."""
        t = time.monotonic()
        frame = self.ingest.read(Path(path))
        if frame is None:
            return []
        self.timer.add("ingest", time.monotonic() - t)
        if arrived is not None:
            self.scheduler.arrived[frame.index] = float(arrived)
        if self.prefetch_features and self.stop_after != "clusters":
            self.features.prefetch(frame)
        if self.clusterer.uses_footprints(frame):
            estimate_ground(self.flight, self.features, self.frames, frame, self.log)
        t = time.monotonic()
        closed = self.clusterer.push(frame)
        self.timer.add("clustering", time.monotonic() - t)
        for cluster in closed:
            self._process_cluster(cluster)
        self.scheduler.collect()
        return closed

    def pause(self) -> list[Cluster]:
        """The stream has paused (a live source yielded :data:`~zedmap_gis.stages.PAUSE`:
        no new frame for a while). Close the open cluster now and process it, as at the
        end of a strip, instead of waiting for frames that may never come; a frame that
        comes later opens a new cluster. Returns the clusters it closed (already processed)."""
        if self._finished:
            raise ZedmapError("this run has already finished")
        t = time.monotonic()
        closed = self.clusterer.pause()
        self.timer.add("clustering", time.monotonic() - t)
        self.log("stream_paused", clusters=[c.id for c in closed])
        if closed:
            frames = sum(len(c.frames) for c in closed)
            self.progress.message(f"zedmap: no new frame for a while: mapping the last {frames} frame(s) now")
        for cluster in closed:
            self._process_cluster(cluster)
        self.previews.pause()
        self.scheduler.collect()
        self.previews.maybe_write()
        return closed

    def _process_cluster(self, cluster: Cluster) -> None:
        """One closed cluster: recorded, bundle-adjusted, its depth maps handed on."""
        self.clusters.append(cluster)
        self.log("cluster_closed", cluster=cluster.id, frames=cluster.frames, window=cluster.window,
                 middle=cluster.middle, reason=cluster.reason)
        write_clusters_geojson(self.out_dir / "clusters.geojson", self.clusters, self.frames, self.local_frame)
        self.progress.update("clusters", 1, f"cluster {cluster.id}")
        if self.stop_after == "clusters":
            return
        # With middle-frame depth against its two window neighbours, the members' PnP poses
        # are not needed for depth: they are found while the depth map is being made. The
        # cover starts the middle's and the window frames' maps first, then adds members.
        mode = self.config.depth.frames
        defer = self.stop_after in ("depth", "all") and (
            (mode == "middle" and self.config.depth.partners <= 2) or mode == "cover")
        self.timer.current = cluster.id
        try:
            result = self.solver.solve(cluster, self.frames, self.windows[-1] if self.windows else None,
                                       defer_members=defer)
        finally:
            self.timer.current = None
        self.windows.append(result)
        self.log("window_done", cluster=cluster.id, fallback=result.fallback, fixed=result.fixed,
                 anchors=len(result.anchors) if result.anchors is not None else 0, **result.stats.to_dict())
        if self.stop_after == "ba":
            return
        if result.fallback:  # metadata poses are metres off: a depth map from them would be wrong
            self.log("depth_not_made", level="warning", cluster=cluster.id,
                     message=f"cluster {cluster.id}: no depth map (its window failed: {result.stats.message})")
            self.scheduler.not_made.append({"cluster": cluster.id, "reason": "window failed"})
            return
        self.scheduler.submit(cluster, result)
        if defer:
            self.timer.current = cluster.id
            try:
                self.solver.localize_pending()
            finally:
                self.timer.current = None
            if mode == "cover" and result.localized:
                self.scheduler.submit(cluster, result, more=True)

    # ------------------------------------------------------------------
    def start_progress(self) -> None:
        """Bars for clusters and depth maps (the caller owns the frames bar)."""
        self.progress.start("clusters", None, "clusters")
        if self.stop_after in ("depth", "all"):
            self.progress.start("depth", None, "depth maps")

    def run(self, paths: Iterable[Path | StreamPause], total: int | None = None) -> RunSummary:
        """Feed every path (a :data:`~zedmap_gis.stages.PAUSE` among them pauses), then finish.
        A list of paths is scanned first (image headers only) for the flight's reference
        camera and size, the most common one."""
        self.ingest.prescan(paths)
        self.progress.start("frames", total, "frames")
        self.start_progress()
        try:
            for p in paths:
                if isinstance(p, StreamPause):
                    self.pause()
                    continue
                self.feed(p)
                self.progress.update("frames", 1, Path(p).name)
        finally:
            self.progress.finish("frames")
        return self.finish()

    def finish(self) -> RunSummary:
        """Close the last cluster, wait for the depth maps, adjust, georeference, write products."""
        if self._finished:
            raise ZedmapError("this run has already finished")
        self._finished = True
        self.previews.finished = True
        missing = self.ingest.missing_from_gnss_csv()
        if missing:
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            self.log.warning(f"{self.config.input.gnss}: {len(missing)} image(s) listed but not found: "
                             f"{', '.join(missing[:5])}{more}")
        try:
            for cluster in self.clusterer.flush():
                self._process_cluster(cluster)
            self.progress.finish("clusters")
            if not self.frames:
                raise ZedmapError("no usable frames" + (
                    f" ({len(self.skipped)} skipped: {self.skipped[0]['reason']})" if self.skipped else ""))
            self.scheduler.collect(wait=True)
            self.previews.stop()
            if self.config.bundle.final_adjustment and self.windows:
                self._final_adjustment()
            self._tie_segments()
            self.features.close()
            self.progress.finish("depth")
            if self.stages.executor is not None:
                self.stages.executor.shutdown()
            if self.stop_after == "all":
                self.progress.message("zedmap: fusing, building and writing the products")
            outcome = self._outcome()  # clusters.geojson in the frame the flight was mapped in
            georef = self.final_georef() if self.stop_after == "all" else None
            products = write_products(outcome, self.fusion, georef, self.stages.writers, self.config, self.log,
                                      self.timer)
        finally:
            self.log.close()
        summary = RunSummary(
            out_dir=self.out_dir, frames=[self.frames[i] for i in sorted(self.frames)], skipped=self.skipped,
            clusters=self.clusters, windows=self.windows, timings=self.timer.as_dict(),
            cluster_timings={c: {k: round(v, 4) for k, v in d.items()} for c, d in self.timer.per_cluster.items()},
            products=products, seconds=time.monotonic() - self.t0, frame=self.local_frame,
            depth_maps=list(self.scheduler.records), depth_skipped=list(self.scheduler.skipped),
            depth_not_made=list(self.scheduler.not_made),
        )
        write_json_atomic(self.out_dir / "run_summary.json", summary.to_dict())
        return summary

    def _outcome(self) -> RunOutcome:
        return RunOutcome(out_dir=self.out_dir, work_dir=self.work_dir, frames=self.frames, clusters=self.clusters,
                          windows=self.windows, local_frame=self.local_frame, depth_records=self.scheduler.records,
                          depth_skipped=self.scheduler.skipped, depth_not_made=self.scheduler.not_made,
                          final_adjustment=self._final_stats, segments=self._segments)

    def _final_adjustment(self) -> None:
        """Adjust every window together (``bundle.final_adjustment``), then fuse the saved
        depth maps again at the refined poses, so that the products and the cameras agree."""
        self.progress.message("zedmap: adjusting every window together")
        result = self.solver.adjust_globally(self.frames, self.windows)
        if result is None:
            self._final_stats = {"status": "not applied (see the run log)"}
            return
        self._final_stats = {"status": "applied", **result.stats}
        if self.stop_after not in ("depth", "all") or not self.scheduler.records:
            return
        t = time.monotonic()
        refuse(self.scheduler.records, self.windows, result.camera, self.fusion)
        self.timer.add("refusion", time.monotonic() - t)
        self._final_stats["refusion_seconds"] = round(time.monotonic() - t, 3)

    def _tie_segments(self) -> None:
        """A flight without GNSS whose pose chain broke into segments: each is georeferenced by
        the control points it sees and moved into the project frame (:func:`.finish.tie_segments`)."""
        lf = self.ingest.local_frame
        if lf is None or lf.georeferenced or len(segments_of(self.windows)) < 2:
            return
        self.solver.localize_pending()
        self._segments = tie_segments(self.windows, self.frames, self.control, self.config.input.crs,
                                      self.config.control.reject_k, self.scheduler.records, self.fusion,
                                      self.georef, self.log)

    def final_georef(self) -> FinalGeoref:
        """The final georeference (computed once the run has finished): the similarity model ->
        project frame from every adjusted frame's GNSS fix and attitude, and from the ground
        control points when ``control.gcp`` is set (:mod:`zedmap_gis.georef.final`)."""
        if self._georef is not None:
            return self._georef
        from ..products.cameras import local_poses, window_cameras

        poses = cameras = None
        if self.control is not None:
            self.solver.localize_pending()
            poses = local_poses(self.windows, Similarity(), fallback_poses=False)
            cameras = window_cameras(self.frames, self.windows)
        result = final_georeference(self.georef, self.ingest.local_frame, self.control, poses, cameras, self.frames,
                                    self.config.input.crs, self.config.control.reject_k, warn=self.log.warning)
        if result.frame is not self.ingest.local_frame and self._finished:
            self.log("project_frame", source="ground control", **result.frame.to_dict())
        if self._finished:  # the windows do not change any more
            self._georef = result
        return result
