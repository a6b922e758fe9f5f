"""Depth scheduling: the depth maps of each solved window handed to the executor, and collected.

An in-process executor (threads, serial; ``Executor.in_process``) runs depth
and fusion together in one task, so a map is fused as soon as it is made. An
executor whose workers are other processes or machines gets a self-contained
task (:func:`zedmap_gis.tasks.predict_depth`: the request and the depth
model's name and parameters); the map comes back and is fused here. Behind a
live stream, maps that still wait for the executor when newer ones come may be
skipped (``depth.max_waiting``, :meth:`DepthScheduler.shed`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..bundle.gates import tilt_deg
from ..config import DepthConfig
from ..depth import DepthCover, build_request, depth_device, depth_frames, save_depth
from ..errors import ZedmapError
from ..georef import Similarity
from ..model import Anchors, Cluster, DepthMap, DepthRequest, Frame, WindowResult
from ..progress import Progress, silent
from .consistency import MapConsistency, trim_to_ground
from .fusion import Fusion
from .summary import StageTimer

logger = logging.getLogger("zedmap_gis")


@dataclass
class MapCounts:
    """Depth maps handed to the executor and fused so far (written from any thread)."""

    submitted: int = 0
    done: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


@dataclass
class DepthModelRef:
    """The depth model of a run: its ``name`` and ``params`` (for out-of-process tasks), the
    ``model`` built here (for in-process ones) and the ``devices`` it can use."""

    name: str
    params: Any
    model: Any = None
    devices: tuple[str, ...] = ("cpu",)


class DepthScheduler:
    """Hands depth maps to an executor, sheds waiting ones behind a live stream, collects results.

    ``pending``: (cluster, future) of the maps not yet collected; ``records``:
    one record per map made (``cluster``, ``frame``, ``path``, ``valid``,
    ``seconds``, with fusion ``fusion_seconds``); ``skipped``: one record per
    map skipped to keep up; ``not_made``: maps not made or not fused (a failed
    window, an oblique frame, a map that contradicts the map so far); ``arrived``: frame index -> arrival time
    (``time.monotonic()`` s) of frames from a live source. ``fusion`` (``None``
    with ``--stop-after depth``) fuses each map; ``on_fused()`` is called after
    each map is saved and fused, in the thread that did it.
    """

    def __init__(
        self,
        executor: Any,
        depth: DepthModelRef,
        config: DepthConfig,
        frames: dict[int, Frame],
        fusion: Fusion | None,
        work_dir: Path,
        log: Callable[..., None],
        timer: StageTimer | None = None,
        progress: Progress | None = None,
        on_fused: Callable[[], None] = lambda: None,
        georef: Callable[[], Similarity] = Similarity,
    ) -> None:
        self.executor = executor
        self.in_process = bool(executor.in_process) if executor is not None else True
        self.depth = depth
        self.config = config
        self.frames = frames
        self.fusion = fusion
        self.work_dir = work_dir
        self.log = log
        self.timer = timer or StageTimer()
        self.progress = progress or silent()
        self.on_fused = on_fused
        self.georef = georef
        self.consistency = MapConsistency(config.max_map_offset_m, config.max_anchor_error)
        # id(future) -> the request's anchors and the window's tie-points (out-of-process maps)
        self._anchors: dict[int, tuple[Anchors, np.ndarray]] = {}
        self.pending: list[tuple[Cluster, Any]] = []
        self.records: list[dict[str, Any]] = []
        self.skipped: list[dict[str, Any]] = []
        self.not_made: list[dict[str, Any]] = []  # maps not made or rejected (cluster, frame, reason)
        self.arrived: dict[int, float] = {}
        self.counts = MapCounts()
        # The ground mapped so far, for depth.frames = "cover" (kept across clusters).
        self.cover = DepthCover(min_gain=config.cover_gain, partners=config.partners)
        self._device: str | None = None  # resolved at the first request

    # ------------------------------------------------------------------
    def submit(self, cluster: Cluster, result: WindowResult, more: bool = False) -> None:
        """Hand the cluster's depth maps to the executor: one task per frame of
        :func:`zedmap_gis.depth.depth_frames` (``depth.frames``), then shed. ``more``: a
        second call for the same cluster once its members are posed (``cover`` adds the
        members that map new ground)."""
        tilted = self._tilted(cluster, result)
        if self.config.frames == "cover":
            # Oblique frames are left out of the cover, so that others map their ground.
            which = depth_frames(cluster, result, "cover", self.cover, usable=lambda f: f not in tilted)
            left_out = [cluster.middle] if cluster.middle in tilted and not more else []
        else:
            chosen = depth_frames(cluster, result, self.config.frames)
            which = [f for f in chosen if f not in tilted]
            left_out = [f for f in chosen if f in tilted]
        for f in left_out:
            record = {"cluster": cluster.id, "frame": f,
                      "reason": f"tilted {tilted[f]:.0f} degrees (limit {self.config.max_tilt_deg:g})"}
            self.not_made.append(record)
            self.log("depth_not_made", level="warning", **record,
                     message=f"cluster {cluster.id}: frame {f} not mapped: {record['reason']}")
        with self.counts.lock:
            self.counts.submitted += len(which)
        if self.in_process:
            futures = [self.executor.submit(self._depth_task, cluster, result, f) for f in which]
        else:
            from ..tasks import predict_depth

            futures = []
            for f in which:
                request = self.request(cluster, result, f)
                futures.append(self.executor.submit(predict_depth, self.depth.name, self.depth.params, request))
                self._anchors[id(futures[-1])] = (request.anchors, result.points)
        self.pending.extend((cluster, fut) for fut in futures)
        self.shed(cluster)

    def _tilted(self, cluster: Cluster, result: WindowResult) -> dict[int, float]:
        """The posed frames of ``cluster`` whose optical axis lies more than ``depth.max_tilt_deg``
        from straight down in the georeferenced frame (an oblique frame in a turn: used for
        tie-points, not mapped), and their tilt (degrees); none when the limit is 0."""
        limit = self.config.max_tilt_deg
        if limit <= 0:
            return {}
        R = self.georef().R
        out = {}
        for f in dict.fromkeys([*cluster.frames, *cluster.window]):
            pose = result.poses.get(f, result.localized.get(f))
            tilt = tilt_deg(R @ pose.R[2]) if pose is not None else 0.0
            if tilt > limit:
                out[f] = tilt
        return out

    def request(self, cluster: Cluster, result: WindowResult, frame: int | None = None) -> DepthRequest:
        """The depth request of one frame of ``cluster`` (the middle by default)."""
        t = time.monotonic()
        if self._device is None:
            self._device = depth_device(self.config.device, self.depth.devices)
        request = build_request(cluster, result, self.frames, width=self.config.width, device=self._device,
                                seed=self.config.seed, reference=frame, partners=self.config.partners,
                                cover=self.cover if self.config.frames == "cover" else None)
        self.timer.add("depth_load", time.monotonic() - t, cluster.id)
        return request

    def _depth_task(self, cluster: Cluster, result: WindowResult, frame: int | None = None) -> dict[str, Any]:
        """Depth of one frame of the cluster, then fusion (runs on an in-process executor)."""
        request = self.request(cluster, result, frame)
        t = time.monotonic()
        depth = self.depth.model.predict(request)
        self.timer.add("depth", time.monotonic() - t, cluster.id)
        return self._finish(cluster, depth, time.monotonic() - t, request.anchors, result.points)

    def _finish(self, cluster: Cluster, depth: DepthMap, seconds: float, anchors: Anchors | None = None,
                ground: np.ndarray | None = None) -> dict[str, Any] | None:
        """Check a map (:mod:`.consistency`), save it to ``work/`` and fuse it; returns its
        record, ``None`` for a map rejected by the checks. Runs where the map was made (an
        executor thread, or here for out-of-process workers), so that it is fused, logged
        and previewed as soon as it is there."""
        depth.cluster = cluster.id
        georef = self.georef()
        trimmed = trim_to_ground(depth, ground, georef) if ground is not None else 0
        reason = self.consistency.check(depth, anchors, georef)
        if reason is not None:
            record = {"cluster": cluster.id, "frame": depth.frame, "reason": reason}
            self.not_made.append(record)
            self.log("depth_rejected", level="warning", **record,
                     message=f"cluster {cluster.id}: depth map of frame {depth.frame} not fused: {reason}")
            with self.counts.lock:
                self.counts.done += 1
            return None
        suffix = "" if depth.frame == cluster.middle else f"_f{depth.frame:05d}"
        path = self.work_dir / f"depth_{cluster.id:04d}{suffix}.npz"
        save_depth(path, depth)
        record = {"cluster": cluster.id, "frame": depth.frame, "path": str(path),
                  "valid": depth.valid_fraction(), "seconds": seconds, "trimmed": trimmed}
        if self.fusion is not None:
            record["fusion_seconds"] = self.fusion.integrate(depth)
            self.timer.add("fusion", record["fusion_seconds"], cluster.id)
        self.log("depth_done", **record)
        with self.counts.lock:
            self.counts.done += 1
        self.on_fused()
        return record

    # ------------------------------------------------------------------
    def shed(self, newest: Cluster) -> None:
        """Skip depth maps that still wait for the executor, oldest first, until at most
        ``depth.max_waiting`` wait (the newest cluster's included; 0 = never skip).

        Only while the run is behind a live stream: a waiting map is skipped only if
        the newest cluster's frames all arrived (:attr:`arrived`, the time a folder
        scan first saw them) later than the waiting map's frames. A batch run (no
        arrival times), or a watch of a folder that was full before it began (one
        scan saw every frame), skips nothing. Only futures that can say they have
        not started (``running()``) and accept ``cancel()`` are skipped.
        """
        limit = int(self.config.max_waiting or 0)
        if limit <= 0:
            return
        new = _arrivals(self.arrived, newest)
        if not new:
            return
        came = min(new)
        waiting = [(c, f) for c, f in self.pending if hasattr(f, "running") and not f.done() and not f.running()]
        excess = len(waiting) - limit
        if excess <= 0:
            return
        dropped = []
        for cluster, fut in waiting:
            if excess <= 0 or cluster.id == newest.id:
                break
            theirs = _arrivals(self.arrived, cluster)
            if not theirs or max(theirs) >= came:
                continue  # the newer frames were there as early: a backlog, not a live lag
            if fut.cancel():
                dropped.append(fut)
                excess -= 1
                record = {"cluster": cluster.id, "frames": list(cluster.frames), "superseded_by": newest.id}
                self.skipped.append(record)
                self.log("depth_skipped", level="warning", **record,
                         message=f"cluster {cluster.id}: depth map skipped to keep up with the stream "
                                 f"(cluster {newest.id} is newer; depth.max_waiting = {limit})")
        if dropped:
            self.pending = [(c, f) for c, f in self.pending if f not in dropped]
            with self.counts.lock:
                self.counts.submitted -= len(dropped)

    def collect(self, wait: bool = False) -> None:
        """Take the finished maps (all of them with ``wait``); a failed one is logged
        ``depth_failed`` and the run goes on."""
        remaining = []
        for cluster, fut in self.pending:
            if not wait and not fut.done():
                remaining.append((cluster, fut))
                continue
            try:
                record = fut.result()
                if not self.in_process:  # a depth map from an out-of-process worker: fuse it here
                    seconds = float(record.info.get("seconds", float("nan")))
                    self.timer.add("depth", seconds, cluster.id)
                    record = self._finish(cluster, record, seconds, *self._anchors.pop(id(fut), (None, None)))
            except ZedmapError:
                raise
            except Exception as exc:
                logger.debug("depth task failed", exc_info=True)
                self.log("depth_failed", level="warning", cluster=cluster.id,
                         message=f"cluster {cluster.id}: depth/fusion failed ({type(exc).__name__}: {exc})")
                continue
            if record is None:  # rejected by the checks (logged)
                continue
            self.records.append(record)
            self.log("cluster_timings", cluster=cluster.id,
                     seconds={k: round(v, 4) for k, v in self.timer.per_cluster.get(cluster.id, {}).items()})
            self.progress.update("depth", 1, f"cluster {cluster.id}")
        self.pending = remaining


def _arrivals(arrived: dict[int, float], cluster: Cluster) -> list[float] | None:
    """Arrival times (monotonic s) of the cluster's frames; ``None`` unless all are known."""
    times = [arrived.get(f) for f in cluster.frames]
    return None if None in times else times  # type: ignore[return-value]
