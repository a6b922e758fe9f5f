"""The incremental runner: one code path from a frame stream to products.

Frames are fed one at a time (:meth:`Runner.feed`); a batch run is a stream
that ends (:meth:`Runner.run` over a folder). For every frame: read metadata,
apply the GNSS CSV, resolve intrinsics, convert GNSS to the project frame,
push to the clusterer. Each closed cluster goes through bundle adjustment at
once (sequential: a window needs the previous window's pose anchors), then a
depth + fusion task is handed to the executor. :meth:`Runner.finish` closes
the last cluster, waits for the tasks, georeferences the reconstruction and
writes the products.

Stages are looked up by name in the plugin registry; the runner never imports
a backend.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .clustering import Clusterer
from .config import RunConfig
from .crs import GeoConverter, crs_string, resolve_crs
from .errors import FrameError, ZedmapError
from .frames import read_camera_file, read_frame, read_gnss_csv, resolve_camera
from .io.atomic import write_json_atomic
from .io.geojson import write_clusters_geojson
from .model import CameraModel, Cluster, Frame, GnssFix, LocalFrame, WindowResult
from .plugins import Registry
from .progress import Progress, silent
from .runlog import RunLog
from .stages import StageContext, StreamPause

if TYPE_CHECKING:
    from .control import GroundControl
    from .georef import Similarity

logger = logging.getLogger("zedmap_gis")

STOP_POINTS = ("clusters", "ba", "depth", "all")

#: After a live preview that took T seconds, the next waits at least ``PREVIEW_REST * T``
#: (a pause's does not): previews take at most a quarter of one core however large the map
#: grows, and leave the rest to the frames (on 2 cores they compete for the same CPU).
PREVIEW_REST = 3.0


@dataclass
class StageTimer:
    """Wall-clock seconds per stage, summed over the run and recorded per cluster.

    ``add(stage, seconds, cluster)`` books time on ``cluster`` (or, when it is
    ``None``, on :attr:`current` -- the cluster whose bundle adjustment is
    running, since that part of the pipeline is sequential).
    """

    totals: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    per_cluster: dict[int, dict[str, float]] = field(default_factory=dict)
    current: int | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, stage: str, seconds: float, cluster: int | None = None) -> None:
        with self._lock:
            self.totals[stage] = self.totals.get(stage, 0.0) + seconds
            self.counts[stage] = self.counts.get(stage, 0) + 1
            c = cluster if cluster is not None else self.current
            if c is not None:
                d = self.per_cluster.setdefault(c, {})
                d[stage] = d.get(stage, 0.0) + seconds

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {
            s: {"seconds": round(t, 4), "calls": self.counts[s]} for s, t in self.totals.items()
        }


@dataclass
class RunSummary:
    """What a run did: frames used and skipped, clusters, windows, depth maps, timings, products.

    ``depth_maps``: one record per depth map made (``cluster``, ``frame`` index,
    ``path`` of the work file, ``valid`` fraction, ``seconds``);
    ``depth_skipped``: one record per depth map skipped to keep up with a stream
    (``depth_model.max_waiting``: ``cluster`` and ``superseded_by``, the cluster
    whose newer map was handed on instead).
    """

    out_dir: Path
    frames: list[Frame]
    skipped: list[dict[str, str]]
    clusters: list[Cluster]
    windows: list[WindowResult]
    timings: dict[str, dict[str, float]]
    products: dict[str, str]
    seconds: float
    frame: LocalFrame | None
    metrics: dict[str, Any] = field(default_factory=dict)
    cluster_timings: dict[int, dict[str, float]] = field(default_factory=dict)
    depth_maps: list[dict[str, Any]] = field(default_factory=list)
    depth_skipped: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "frames_used": len(self.frames),
            "frames_skipped": self.skipped,
            "clusters": [
                {
                    "id": c.id,
                    "frames": c.frames,
                    "window": c.window,
                    "middle": c.middle,
                    "reason": c.reason,
                }
                for c in self.clusters
            ],
            "windows": [
                {"cluster": w.cluster, "fallback": w.fallback, "fixed": w.fixed, **w.stats.to_dict()}
                for w in self.windows
            ],
            "depth_maps": self.depth_maps,
            "depth_skipped": self.depth_skipped,
            "timings": self.timings,
            "cluster_timings": self.cluster_timings,
            "products": self.products,
            "seconds": round(self.seconds, 3),
            "frame": self.frame.to_dict() if self.frame else None,
            "metrics": self.metrics,
        }


class Runner:
    """Feeds frames through clustering, BA, depth and fusion, then writes products.

    ``stop_after`` ends the pipeline early: ``"clusters"`` (ingestion and
    clustering only: ``clusters.geojson``), ``"ba"`` (poses and anchors),
    ``"depth"`` (depth maps, no fusion), ``"all"``.
    """

    def __init__(
        self,
        config: RunConfig,
        registry: Registry,
        out_dir: str | Path,
        progress: Progress | None = None,
        stop_after: str = "all",
    ) -> None:
        if stop_after not in STOP_POINTS:
            raise ZedmapError(f"stop_after must be one of {', '.join(STOP_POINTS)}")
        self.config = config
        self.registry = registry
        self._depth_device: str | None = None  # resolved once, at the first depth request
        self.out_dir = Path(out_dir)
        self.progress = progress or silent()
        self.stop_after = stop_after
        self.t0 = time.monotonic()
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ZedmapError("output path exists and is not a folder", self.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.work_dir = self.out_dir / "work"
        self.work_dir.mkdir(exist_ok=True)
        log_path = self.out_dir / "run_log.jsonl"
        if log_path.exists():
            log_path.unlink()
        self.log = RunLog(log_path)
        self.timer = StageTimer()
        config.save(self.out_dir / "used_config.json")
        self.log("run_started", config=config.to_dict(), stop_after=stop_after, wall_time=time.time())

        inp = config.input
        self.camera_file: CameraModel | None = read_camera_file(inp.camera) if inp.camera else None
        self.gnss_csv: dict[str, GnssFix] | None = read_gnss_csv(inp.gnss) if inp.gnss else None
        ctl = config.control
        self.control: GroundControl | None = None
        if ctl.gcp:
            from .control import load_ground_control

            self.control = load_ground_control(ctl.gcp, ctl.check_points, ctl.sigma_xy, ctl.sigma_z)
        self._georef: tuple[Similarity, dict[str, Any]] | None = None
        self.frames: dict[int, Frame] = {}
        self.skipped: list[dict[str, str]] = []
        self.clusters: list[Cluster] = []
        self.windows: list[WindowResult] = []
        self.local_frame: LocalFrame | None = None
        self._geo: GeoConverter | None = None
        self._flight_size: tuple[int, int] | None = None
        self._flight_camera: CameraModel | None = None
        self._warned_guess = False
        self._next_index = 0
        self.ground_z: float | None = None
        self._futures: list[tuple[Cluster, Future[Any]]] = []
        self._depth_skipped: list[dict[str, Any]] = []  # maps skipped to keep up (depth_model.max_waiting)
        self._arrived: dict[int, float] = {}  # frame index -> arrival (monotonic s), from a live source
        self._fuse_lock = threading.Lock()
        self._depth_records: list[dict[str, Any]] = []
        self._finished = False
        self.live_previews = False  # set by ``zedmap watch``: rewrite DSM/ortho previews while mapping
        self._previews_done = 0
        self._maps_submitted = 0  # depth maps handed to the executor
        self._preview_at: int | None = None  # a preview is due once this many maps are fused (a pause)
        self._maps_previewed = 0  # fused maps drawn in the last preview
        self._maps_done = 0  # depth maps fused (any thread)
        self._count_lock = threading.Lock()
        self._preview_lock = threading.Lock()  # held while a preview is due or being written
        self._preview_mosaic: Any = None  # the live previews' drawing (zedmap watch)
        self._preview_thread: ThreadPoolExecutor | None = None
        self._preview_not_before = 0.0  # monotonic time before which no preview starts (but a pause's)

        self.context = StageContext(out_dir=self.out_dir, log=self.log, config=config.to_dict())
        self.clusterer = Clusterer(
            self.height_of,
            min_overlap=config.clustering.min_overlap,
            mode=config.clustering.mode if inp.use_gnss else "triples",
            max_frames=config.clustering.max_frames,
            hold_for_tail=config.clustering.hold_for_tail,
        )
        # Stage instances (a missing optional dependency fails here, before any work).
        self.stages: dict[str, Any] = {}
        needed = ["matcher", "bundle_adjuster"]
        if stop_after in ("depth", "all"):
            needed += ["depth_model", "executor"]
        if stop_after == "all":
            needed += ["fuser"]
        for stage in needed:
            sc = config.stage(stage)
            self.stages[stage] = registry.create(stage, sc.name, sc.params, self.context)
        self.writers = [
            (name, registry.create("writer", name, registry.get("writer", name).impl.params_type(), self.context))
            for name in (config.products.writers if stop_after == "all" else [])
        ]
        self._solver = None  # created on the first cluster (needs the flight camera)
        self._final_stats: dict[str, Any] = {"status": "off"}
        # Extract each frame's features in the background as it arrives: worth it when
        # frames trickle in (watch); in a batch run it only competes for the cores.
        self.prefetch_features = False

    # ------------------------------------------------------------------
    # Ingestion
    # ------------------------------------------------------------------
    def _skip(self, path: Path, reason: str) -> None:
        self.skipped.append({"path": str(path), "reason": reason})
        self.log("frame_skipped", level="warning", path=str(path), reason=reason,
                 message=f"skipped {path}: {reason}")
        self.progress.message(f"zedmap: skipped {path}: {reason}")

    def ingest(self, path: Path) -> Frame | None:
        """Read one frame and bring it into the project frame; ``None`` if skipped."""
        t = time.monotonic()
        try:
            frame = read_frame(path)
            if self.gnss_csv is not None:
                fix = self.gnss_csv.get(frame.name)
                if fix is not None:
                    frame.gnss = fix
                elif frame.gnss is not None:
                    frame.warnings.append("not in the GNSS CSV: using EXIF GPS")
            if not self.config.input.use_gnss:
                frame.gnss = None
            size = (frame.width, frame.height)
            if self._flight_size is None:
                self._flight_size = size
            elif size != self._flight_size:
                raise FrameError(
                    f"image is {size[0]}x{size[1]} but the flight's images are "
                    f"{self._flight_size[0]}x{self._flight_size[1]}",
                    path,
                )
            if self._flight_camera is None:
                self._flight_camera = resolve_camera(frame, self.camera_file)
                if self._flight_camera.guessed and not self._warned_guess:
                    self._warned_guess = True
                    self.log.warning(
                        f"intrinsics guessed from EXIF ({self._flight_camera.source}, "
                        f"f = {self._flight_camera.fx:.1f} px): give a camera file (--camera) "
                        "for calibrated values ('zedmap calibrate' makes one from a flight)",
                        path=str(path),
                    )
            frame.camera = self._flight_camera
            self._place(frame)
        except FrameError as exc:
            self._skip(path, str(exc).removeprefix(f"{path}: "))
            return None
        frame.index = self._next_index
        self._next_index += 1
        self.frames[frame.index] = frame
        for w in frame.warnings:
            self.log("frame_warning", path=str(path), message=w)
        self.log("frame_ingested", **frame.summary())
        self.timer.add("ingest", time.monotonic() - t)
        return frame

    def _place(self, frame: Frame) -> None:
        """Set the local frame on the first frame and the frame's GNSS position."""
        if self.local_frame is None:
            if frame.gnss is not None:
                crs = resolve_crs(self.config.input.crs, frame.gnss.lat, frame.gnss.lon)
                self._geo = GeoConverter(crs)
                alt = frame.gnss.altitude if frame.gnss.altitude is not None else 0.0
                xyz = self._geo.to_projected(frame.gnss.lat, frame.gnss.lon, alt)[0]
                self.local_frame = LocalFrame(crs=crs_string(crs), origin=_rounded_origin(xyz))
                self.log("project_frame", **self.local_frame.to_dict())
            else:
                metric = self.config.input.flight_height is not None
                self.local_frame = LocalFrame(
                    crs=None, origin=np.zeros(3), georeferenced=False, metric=metric
                )
                self.log.warning(
                    "no GNSS on the first frame: the run is not georeferenced (local frame"
                    + (", metric from --flight-height)" if metric else ", arbitrary scale)"),
                )
        if frame.gnss is not None and self._geo is not None:
            alt = frame.gnss.altitude
            if alt is None:
                alt = frame.relative_altitude if frame.relative_altitude is not None else 0.0
                frame.warnings.append("GPS has no altitude")
            xyz = self._geo.to_projected(frame.gnss.lat, frame.gnss.lon, alt)[0]
            frame.position = xyz - self.local_frame.origin
        else:
            frame.position = None

    # ------------------------------------------------------------------
    # Height above ground (for footprints)
    # ------------------------------------------------------------------
    def height_of(self, frame: Frame) -> float | None:
        """Height above ground of ``frame`` in metres, from the best source available.

        A user flight height wins, then DJI's relative altitude, then the
        ground level estimated from the last bundle-adjustment window's
        tie-points, then a two-view estimate from the first frames.
        """
        if self.config.input.flight_height is not None:
            return float(self.config.input.flight_height)
        if frame.relative_altitude is not None and frame.relative_altitude > 1.0:
            return float(frame.relative_altitude)
        if frame.position is None:
            return None
        if self.ground_z is None:
            self._bootstrap_ground(frame)
        if self.ground_z is None:
            return None
        h = float(frame.position[2] - self.ground_z)
        return h if h > 1.0 else None

    def _bootstrap_ground(self, frame: Frame) -> None:
        """Ground level from the first two GNSS frames: two-view triangulation, GNSS baseline."""
        if getattr(self, "_bootstrap_tried", False):
            return
        others = [f for f in self.frames.values() if f.position is not None and f.index != frame.index]
        if not others:
            return
        self._bootstrap_tried = True
        from .bundle.bootstrap import ground_from_pair

        solver = self._window_solver()
        z = ground_from_pair(solver.store, others[0], frame, self._flight_camera, self.log)
        if z is not None:
            self.ground_z = z
            self.log("ground_estimate", source="two-view", ground_z=z)
        else:
            self.log.warning(
                "could not estimate the height above ground from the first frames: clusters "
                "grow to their length cap until bundle adjustment gives the ground level "
                "(give --flight-height to avoid this)"
            )

    # ------------------------------------------------------------------
    # Clusters
    # ------------------------------------------------------------------
    def _window_solver(self) -> Any:
        if self._solver is None:
            from .bundle import WindowSolver

            self._solver = WindowSolver(
                matcher=self.stages["matcher"],
                matcher_params=self.config.matcher.params,
                backend=self.stages["bundle_adjuster"],
                backend_name=self.config.bundle_adjuster.name,
                params=self.config.bundle_adjuster.params,
                log=self.log,
                timer=self.timer.add,
                work_dir=self.work_dir,
                metric=self.local_frame.metric if self.local_frame else True,
                flight_height=self.config.input.flight_height,
            )
        return self._solver

    def feed(self, path: str | Path, arrived: float | None = None) -> list[Cluster]:
        """Process one more frame; returns the clusters it closed (already processed).

        ``arrived``: when the frame appeared (``time.monotonic()`` seconds; a live
        source's arrival time), which lets ``depth_model.max_waiting`` tell a
        stream the run is behind from a backlog of frames that were all there
        already (see :meth:`_shed_waiting_depth`)."""
        frame = self.ingest(Path(path))
        if frame is None:
            return []
        if arrived is not None:
            self._arrived[frame.index] = float(arrived)
        if self.prefetch_features and self.stop_after != "clusters":
            self._window_solver().store.prefetch(frame)
        t = time.monotonic()
        closed = self.clusterer.push(frame)
        self.timer.add("clustering", time.monotonic() - t)
        for cluster in closed:
            self._process_cluster(cluster)
        self._collect_finished()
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
        with self._count_lock:
            if self.live_previews and self._maps_submitted > self._maps_previewed:
                # The user may be waiting for the whole map so far (a landing, a battery
                # change): a preview once every map made before the pause is fused.
                self._preview_at = self._maps_submitted
        self._collect_finished()
        self._maybe_write_previews()
        return closed

    def _process_cluster(self, cluster: Cluster) -> None:
        self.clusters.append(cluster)
        self.log(
            "cluster_closed", cluster=cluster.id, frames=cluster.frames, window=cluster.window,
            middle=cluster.middle, reason=cluster.reason,
        )
        write_clusters_geojson(
            self.out_dir / "clusters.geojson", self.clusters, self.frames, self.local_frame
        )
        self.progress.update("clusters", 1, f"cluster {cluster.id}")
        if self.stop_after == "clusters":
            return
        solver = self._window_solver()
        previous = self.windows[-1] if self.windows else None
        # With middle-frame depth only, the members' PnP poses are not needed for
        # depth: they are found while the depth map is being made.
        # (More than two partners draw on the members' poses, so those are found first.)
        defer = (self.stop_after in ("depth", "all") and self._depth_frames_mode == "middle"
                 and getattr(self.config.depth_model.params, "partners", 2) <= 2)
        self.timer.current = cluster.id
        try:
            result = solver.solve(cluster, self.frames, self._flight_camera, previous, defer_members=defer)
        finally:
            self.timer.current = None
        self.windows.append(result)
        self._update_from_window(result)
        self.log("window_done", cluster=cluster.id, fallback=result.fallback, fixed=result.fixed,
                 anchors=len(result.anchors) if result.anchors is not None else 0,
                 **result.stats.to_dict())
        if self.stop_after == "ba":
            return
        self._futures.extend((cluster, fut) for fut in self._submit_depth(cluster, result))
        self._shed_waiting_depth(cluster)
        if defer:
            self.timer.current = cluster.id
            try:
                solver.localize_pending()
            finally:
                self.timer.current = None

    @property
    def _depth_frames_mode(self) -> str:
        """``depth_model.frames`` (``"middle"`` for parameters of a backend that lack it)."""
        return getattr(self.config.depth_model.params, "frames", "middle")

    def _update_from_window(self, result: WindowResult) -> None:
        """Ground level and camera heading offset learnt from the newest window."""
        if result.fallback or len(result.points) < 10:
            return
        self.ground_z = float(np.median(result.points[:, 2]))
        if result.camera is not None:
            self._flight_camera = result.camera
        offset = self._solver.heading_offset if self._solver is not None else None
        if offset is not None:
            self.clusterer.heading_offset = offset

    def _request(self, cluster: Cluster, result: WindowResult, frame: int | None = None) -> Any:
        from .depth import build_request, depth_device

        params = self.config.depth_model.params
        t = time.monotonic()
        if self._depth_device is None:
            impl = self.registry.get("depth_model", self.config.depth_model.name).impl
            self._depth_device = depth_device(params.device, impl.devices)
        request = build_request(
            cluster, result, self.frames, width=params.width,
            device=self._depth_device, seed=params.seed, reference=frame,
            partners=getattr(params, "partners", 2),
        )
        self.timer.add("depth_load", time.monotonic() - t, cluster.id)
        return request

    def _submit_depth(self, cluster: Cluster, result: WindowResult) -> list[Any]:
        """Hand the cluster's depth maps (and, in process, fusion) to the executor: one task
        per frame of :func:`zedmap_gis.depth.depth_frames` (``depth_model.frames``).

        In-process executors (threads, serial) run depth and fusion together in
        the task. An executor whose workers are other processes or machines
        (``in_process = False``) gets a self-contained task: the request and
        the depth model's name and parameters; the depth map comes back and is
        fused here.
        """
        from .depth import depth_frames

        executor = self.stages["executor"]
        sc = self.config.depth_model
        which = depth_frames(cluster, result, self._depth_frames_mode)
        with self._count_lock:
            self._maps_submitted += len(which)
        if getattr(executor, "in_process", True):
            return [executor.submit(self._depth_task, cluster, result, f) for f in which]
        from .tasks import predict_depth

        return [executor.submit(predict_depth, sc.name, sc.params, self._request(cluster, result, f))
                for f in which]

    def _shed_waiting_depth(self, newest: Cluster) -> None:
        """Skip depth maps that still wait for the executor, oldest first, until at most
        ``depth_model.max_waiting`` wait (the newest cluster's included; 0 = never skip).

        Only while the run is behind a live stream: a waiting map is skipped only if
        the newest cluster's frames all arrived (:meth:`feed`'s ``arrived``, the
        time a folder scan first saw them) later than the waiting map's frames. A
        batch run (no arrival times), or a watch of a folder that was full before
        it began (one scan saw every frame), skips nothing. Only futures that can
        say they have not started (``running()``) and accept ``cancel()`` are
        skipped; a skipped map is logged ``depth_skipped`` with the cluster whose
        newer map superseded it.
        """
        limit = int(getattr(self.config.depth_model.params, "max_waiting", 0) or 0)
        if limit <= 0:
            return
        new = _arrivals(self._arrived, newest)
        if not new:
            return
        came = min(new)
        waiting = [(c, f) for c, f in self._futures
                   if hasattr(f, "running") and not f.done() and not f.running()]
        excess = len(waiting) - limit
        if excess <= 0:
            return
        dropped = []
        for cluster, fut in waiting:
            if excess <= 0 or cluster.id == newest.id:
                break
            theirs = _arrivals(self._arrived, cluster)
            if not theirs or max(theirs) >= came:
                continue  # the newer frames were there as early: a backlog, not a live lag
            if fut.cancel():
                dropped.append(fut)
                excess -= 1
                record = {"cluster": cluster.id, "frames": list(cluster.frames), "superseded_by": newest.id}
                self._depth_skipped.append(record)
                self.log("depth_skipped", level="warning", **record,
                         message=f"cluster {cluster.id}: depth map skipped to keep up with the stream "
                                 f"(cluster {newest.id} is newer; depth_model.max_waiting = {limit})")
        if dropped:
            self._futures = [(c, f) for c, f in self._futures if f not in dropped]
            with self._count_lock:
                self._maps_submitted -= len(dropped)

    def _depth_task(self, cluster: Cluster, result: WindowResult, frame: int | None = None) -> dict[str, Any]:
        """Depth of one frame of the cluster (the middle by default), then fusion (runs on the executor)."""
        request = self._request(cluster, result, frame)
        t = time.monotonic()
        depth = self.stages["depth_model"].predict(request)
        self.timer.add("depth", time.monotonic() - t, cluster.id)
        return self._finish_depth(cluster, depth, time.monotonic() - t)

    def _finish_depth(self, cluster: Cluster, depth: Any, t_depth: float) -> dict[str, Any]:
        """Save a cluster's depth map and fuse it; returns the record of the depth map.

        Runs where the map was made (an executor thread, or the main thread for
        out-of-process workers), so ``depth_done`` is logged, and a live preview
        written when due, as soon as the map is fused rather than when the main
        thread next looks (at the next frame).
        """
        from .depth import save_depth

        depth.cluster = cluster.id
        suffix = "" if depth.frame == cluster.middle else f"_f{depth.frame:05d}"
        path = self.work_dir / f"depth_{cluster.id:04d}{suffix}.npz"
        save_depth(path, depth)
        record = {"cluster": cluster.id, "frame": depth.frame, "path": str(path),
                  "valid": depth.valid_fraction(), "seconds": t_depth}
        if self.stop_after == "all":
            t = time.monotonic()
            with self._fuse_lock:
                self.stages["fuser"].integrate(depth)
            record["fusion_seconds"] = time.monotonic() - t
            self.timer.add("fusion", record["fusion_seconds"], cluster.id)
        self.log("depth_done", **record)
        with self._count_lock:
            self._maps_done += 1
        self._maybe_write_previews()
        return record

    def _collect_finished(self, wait: bool = False) -> None:
        remaining = []
        for cluster, fut in self._futures:
            if not wait and not fut.done():
                remaining.append((cluster, fut))
                continue
            try:
                record = fut.result()
                if not isinstance(record, dict):  # a depth map from an out-of-process worker
                    seconds = float(record.info.get("seconds", float("nan")))
                    self.timer.add("depth", seconds, cluster.id)
                    record = self._finish_depth(cluster, record, seconds)
            except ZedmapError:
                raise
            except Exception as exc:
                logger.debug("depth task failed", exc_info=True)
                self.log("depth_failed", level="warning", cluster=cluster.id,
                         message=f"cluster {cluster.id}: depth/fusion failed ({type(exc).__name__}: {exc})")
                continue
            self._depth_records.append(record)
            self.log("cluster_timings", cluster=cluster.id,
                     seconds={k: round(v, 4) for k, v in self.timer.per_cluster.get(cluster.id, {}).items()})
            self.progress.update("depth", 1, f"cluster {cluster.id}")
        self._futures = remaining

    def _maybe_write_previews(self) -> None:
        """Live ``preview_dsm.tif``/``preview_ortho.tif`` every ``products.preview_every`` fused clusters,
        and once the maps made before a pause of the stream are fused (:meth:`pause`).

        Only with :attr:`live_previews` (``zedmap watch``). Called by whichever
        thread fused a map; the preview is written on the runner's own preview
        thread (:meth:`_start_preview`), so that the depth and fusion worker
        goes on with the next frame (a preview of a 2.4-million-point map takes
        about 1.8 s on 2 cores). One preview at a time: one that comes due while
        another is being written is written after it. After a preview, the next
        waits :data:`PREVIEW_REST` times as long as that one took, except the
        one a pause asked for.
        """
        every = self.config.products.preview_every
        if not self.live_previews or every <= 0 or "fuser" not in self.stages or self._finished:
            return
        if not self._preview_lock.acquire(blocking=False):
            return  # one is being written; it looks again when done
        with self._count_lock:
            done = self._maps_done
            paused = self._preview_at is not None and done >= self._preview_at
            due = done // every
            if not paused and (due <= self._previews_done or time.monotonic() < self._preview_not_before):
                self._preview_lock.release()
                return
            if paused:
                self._preview_at = None
            self._previews_done = due
            self._maps_previewed = done
        self._start_preview()

    def _start_preview(self) -> None:
        """Write a preview on the preview thread (started on first use); it releases
        ``_preview_lock`` when done."""
        if self._preview_thread is None:
            self._preview_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="zedmap-preview")
        try:
            self._preview_thread.submit(self._preview_job)
        except RuntimeError:  # shut down: the run is finishing and writes its products
            self._preview_lock.release()

    def _preview_job(self) -> None:
        t = time.monotonic()
        try:
            self._write_previews()
        finally:
            now = time.monotonic()
            self._preview_not_before = now + PREVIEW_REST * (now - t)
            self._preview_lock.release()
        self._maybe_write_previews()  # one may have come due (a pause) while this one was written

    def _stop_previews(self) -> None:
        """Wait for a preview being written (before the products are written)."""
        if self._preview_thread is not None:
            self._preview_thread.shutdown(wait=True)

    def _write_previews(self) -> None:
        from .products.preview import PreviewMosaic, write_previews

        if self._preview_mosaic is None:
            self._preview_mosaic = PreviewMosaic()  # what earlier previews drew, kept for the next

        t = time.monotonic()
        try:
            with self._fuse_lock:
                cloud = self.stages["fuser"].snapshot()
            georef = self._solver.georef if self._solver is not None else None
            paths = write_previews(self.out_dir, cloud, georef, self.local_frame, self.config,
                                   mosaic=self._preview_mosaic)
        except Exception as exc:  # a preview must never stop a live flight
            logger.debug("preview failed", exc_info=True)
            self.log("preview_failed", level="warning",
                     message=f"live preview failed ({type(exc).__name__}: {exc})")
            return
        self.timer.add("previews", time.monotonic() - t)
        self.log("preview_written", maps=self._maps_done, points=len(cloud),
                 redraws=self._preview_mosaic.redraws, seconds=round(time.monotonic() - t, 3),
                 paths=[str(p) for p in paths])

    # ------------------------------------------------------------------
    # Whole runs
    # ------------------------------------------------------------------
    def start_progress(self) -> None:
        """Bars for clusters and depth maps (the caller owns the frames bar)."""
        self.progress.start("clusters", None, "clusters")
        if self.stop_after in ("depth", "all"):
            self.progress.start("depth", None, "depth maps")

    def run(self, paths: Iterable[Path | StreamPause], total: int | None = None) -> RunSummary:
        """Feed every path (a :data:`~zedmap_gis.stages.PAUSE` among them pauses), then finish."""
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
        """Close the last cluster, wait for tasks, georeference, write products."""
        if self._finished:
            raise ZedmapError("this run has already finished")
        self._finished = True
        if self.gnss_csv is not None:
            seen = {f.name for f in self.frames.values()} | {Path(s["path"]).name for s in self.skipped}
            missing = sorted(set(self.gnss_csv) - seen)
            if missing:
                more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
                self.log.warning(
                    f"{self.config.input.gnss}: {len(missing)} image(s) listed but not found: "
                    f"{', '.join(missing[:5])}{more}"
                )
        try:
            for cluster in self.clusterer.flush():
                self._process_cluster(cluster)
            self.progress.finish("clusters")
            if not self.frames:
                raise ZedmapError(
                    "no usable frames"
                    + (f" ({len(self.skipped)} skipped: {self.skipped[0]['reason']})" if self.skipped else "")
                )
            self._collect_finished(wait=True)
            self._stop_previews()
            if self._solver is not None and self._solver.params.final_adjustment and self.windows:
                self._final_adjustment()
            if self._solver is not None:
                self._solver.store.close()
            self.progress.finish("depth")
            if "executor" in self.stages:
                self.stages["executor"].shutdown()
            if self.stop_after == "all":
                self.progress.message("zedmap: fusing, building and writing the products")
            products = self._write_products()
        finally:
            self.log.close()
        summary = RunSummary(
            out_dir=self.out_dir,
            frames=[self.frames[i] for i in sorted(self.frames)],
            skipped=self.skipped,
            clusters=self.clusters,
            windows=self.windows,
            timings=self.timer.as_dict(),
            cluster_timings={c: {k: round(v, 4) for k, v in d.items()} for c, d in self.timer.per_cluster.items()},
            products=products,
            seconds=time.monotonic() - self.t0,
            frame=self.local_frame,
            depth_maps=list(self._depth_records),
            depth_skipped=list(self._depth_skipped),
        )
        write_json_atomic(self.out_dir / "run_summary.json", summary.to_dict())
        return summary

    def _final_adjustment(self) -> None:
        """Adjust every window together (``bundle_adjuster.final_adjustment``), then move the
        saved depth maps to the refined poses and fuse them again, so that the products
        and the cameras agree."""
        from .bundle.final import with_intrinsics
        from .depth import load_depth, save_depth

        self.progress.message("zedmap: adjusting every window together")
        result = self._solver.adjust_globally(self.frames, self.windows)
        if result is None:
            self._final_stats = {"status": "not applied (see the run log)"}
            return
        self._final_stats = {"status": "applied", **result.stats}
        if self.stop_after not in ("depth", "all") or not self._depth_records:
            return
        t = time.monotonic()
        by_cluster = {w.cluster: w for w in self.windows}
        fuser = None
        if self.stop_after == "all":
            sc = self.config.fuser
            self.stages["fuser"] = None  # the old volume goes before the new one is built
            self.stages["fuser"] = fuser = self.registry.create("fuser", sc.name, sc.params, self.context)
        for rec in sorted(self._depth_records, key=lambda r: (r["cluster"], r["frame"])):
            w = by_cluster.get(rec["cluster"])
            pose = None if w is None or w.fallback else w.poses.get(rec["frame"], w.localized.get(rec["frame"]))
            depth = load_depth(Path(rec["path"]))
            if pose is not None:
                # The map's pixels keep their depths; their rays follow the refined camera and pose
                # (a principal point that moves by tens of pixels turns the rays by a degree).
                depth.pose = pose
                depth.camera = with_intrinsics(depth.camera, result.camera)
                save_depth(Path(rec["path"]), depth)
            if fuser is not None:
                fuser.integrate(depth)
        self.timer.add("refusion", time.monotonic() - t)
        self._final_stats["refusion_seconds"] = round(time.monotonic() - t, 3)

    def final_georef(self) -> tuple[Similarity | None, dict[str, Any]]:
        """The similarity model -> project frame of the run (computed once it has finished): from
        the GNSS fixes and gimbal attitudes of every adjusted frame, and from the ground
        control points when ``control.gcp`` is set (:mod:`zedmap_gis.control`)."""
        if self._solver is None:
            return None, {"status": "no BA"}
        if self._georef is not None:
            return self._georef
        from .control import control_observations, control_summary
        from .georef import Similarity
        from .products.cameras import local_poses, window_cameras

        control, records, error, project = None, None, None, self.local_frame
        if self.control is not None:
            try:
                if project is None:
                    raise ZedmapError("ground control: no frame was placed", self.control.gcp.path)
                if not project.georeferenced:
                    project = self._control_frame()
                self._solver.localize_pending()
                control, records = control_observations(
                    self.control, local_poses(self.windows, Similarity(), fallback_poses=False),
                    window_cameras(self.frames, self.windows), self.frames, project, log=self.log.warning,
                )
            except ZedmapError as exc:
                self.log.warning(f"ground control not used: {exc}")
                error = str(exc)
        georef, stats = self._solver.final_georef(control, self.config.control.reject_k)
        if project is not self.local_frame and stats.get("status") == "ok" and self._finished:
            # A flight without GNSS, georeferenced by its control points alone.
            self.local_frame = project
            self.log("project_frame", source="ground control", **project.to_dict())
        if self.control is not None:
            stats["control"] = control_summary(self.control, records, stats, self.config.control.reject_k, error)
            used = stats["control"].get("names")
            if used is not None and len(used) < 3:
                self.log.warning(f"{self.control.gcp.path}: only {len(used)} control point(s) triangulated: "
                                 "the georeference rests mostly on GNSS")
        if self._finished:  # the windows do not change any more
            self._georef = (georef, stats)
        return georef, stats

    def _control_frame(self) -> LocalFrame:
        """The project frame of a flight without GNSS, from its ground control points: the
        configured CRS (``input.crs``), else the GCP list's own when it is projected, else
        the UTM zone of its first marker; the origin rounded near the markers' mean."""
        from pyproj import CRS, Transformer

        gcp = self.control.gcp
        own = CRS.from_user_input(gcp.crs)
        name = self.config.input.crs
        try:
            if name in ("auto", "", None) and own.is_projected:
                crs = resolve_crs(gcp.crs)
            elif name in ("auto", "", None):
                x, y, _ = next(iter(gcp.markers.values()))
                lon, lat = Transformer.from_crs(own, "EPSG:4326", always_xy=True).transform(x, y)
                crs = resolve_crs("auto", lat, lon)
            else:
                crs = resolve_crs(name)
        except ZedmapError as exc:
            raise ZedmapError(f"ground control: {exc}", gcp.path) from None
        xyz = np.array(list(gcp.to_crs(crs_string(crs)).values()), dtype=float).mean(axis=0)
        return LocalFrame(crs=crs_string(crs), origin=_rounded_origin(xyz), georeferenced=True, metric=True)

    def _write_products(self) -> dict[str, str]:
        written: dict[str, str] = {}
        clusters_path = self.out_dir / "clusters.geojson"
        write_clusters_geojson(clusters_path, self.clusters, self.frames, self.local_frame)
        written["clusters"] = str(clusters_path)
        if self.stop_after != "all":
            return written
        from .products import build_products

        t = time.monotonic()
        fused = [self.stages["fuser"].finalize()]  # handed on below without a reference here
        self.timer.add("fusion_finalize", time.monotonic() - t)
        georef, georef_stats = self.final_georef()
        self.log("georeference", **georef_stats)
        t = time.monotonic()
        products = build_products(
            cloud=fused.pop(),
            georef=georef,
            georef_stats=georef_stats,
            depth_records=self._depth_records,
            frames=self.frames,
            windows=self.windows,
            clusters=self.clusters,
            local_frame=self.local_frame,
            config=self.config,
            log=self.log,
            spill_dir=self.work_dir,
        )
        _remove_tree(self.work_dir / "fusion")  # the fuser's chunks, now in the products' own
        self.timer.add("products", time.monotonic() - t)
        products.report["timings"] = self.timer.as_dict()
        products.report["final_adjustment"] = self._final_stats
        if self._depth_skipped:
            products.report["depth_skipped"] = list(self._depth_skipped)
        t = time.monotonic()
        # Writers are independent: run them side by side (GDAL, LAZ compression and
        # zlib release the GIL), each timed on its own.
        from concurrent.futures import ThreadPoolExecutor

        def write(item: tuple[str, Any]) -> tuple[str, list[Path], float]:
            name, writer = item
            t0 = time.monotonic()
            paths = writer.write(products, self.out_dir)
            return name, paths, time.monotonic() - t0

        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="zedmap-writer") as pool:
            for name, paths, seconds in pool.map(write, self.writers):
                self.timer.add(f"write_{name}", seconds)
                for p in paths:
                    written[f"{name}:{Path(p).name}"] = str(p)
        self.timer.add("writing", time.monotonic() - t)
        _remove_tree(self.work_dir / "cloud")  # the cloud's chunks: written to the LAZ by now
        return written


def _arrivals(arrived: dict[int, float], cluster: Cluster) -> list[float] | None:
    """Arrival times (monotonic s) of the cluster's frames; ``None`` unless all are known."""
    times = [arrived.get(f) for f in cluster.frames]
    return None if None in times else times  # type: ignore[return-value]


def _rounded_origin(xyz: np.ndarray) -> np.ndarray:
    """A local frame's origin near CRS point ``xyz`` (metres): x, y to 100 m, z to 1 m."""
    return np.array([round(xyz[0], -2), round(xyz[1], -2), round(xyz[2])])


def _remove_tree(path: Path) -> None:
    """Delete a work folder of chunk files (a missing one is fine)."""
    import shutil

    shutil.rmtree(path, ignore_errors=True)
