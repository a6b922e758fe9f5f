"""Live previews while mapping (``zedmap watch``): ``preview_dsm.tif`` and ``preview_ortho.tif``.

Rewritten every ``products.preview_every`` fused depth maps, and once the maps
made before a pause of the stream are fused. A preview is written on a thread
of its own, so that the depth and fusion worker goes on with the next frame;
one at a time (one that comes due meanwhile is written after it). After a
preview that took T seconds the next waits at least :data:`PREVIEW_REST` x T
(a pause's does not), so previews take at most a quarter of one core however
large the map grows.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from ..georef import Similarity
from ..model import LocalFrame
from .fusion import Fusion
from .scheduler import MapCounts
from .summary import StageTimer

logger = logging.getLogger("zedmap_gis")

#: After a preview that took T seconds, the next waits at least ``PREVIEW_REST * T``.
PREVIEW_REST = 3.0


class LivePreviews:
    """The previews of one run; off until :attr:`enabled` is set (``zedmap watch``).

    ``counts``: the depth maps submitted and fused (the scheduler's);
    ``georef()`` and ``local_frame()`` give the current georeference and
    project frame; ``config`` is the run's (``products``: ``preview_every``,
    ``dsm_cell``).
    """

    def __init__(
        self,
        out_dir: Path,
        fusion: Fusion | None,
        counts: MapCounts,
        georef: Callable[[], Similarity | None],
        local_frame: Callable[[], LocalFrame | None],
        config: Any,
        log: Callable[..., None],
        timer: StageTimer | None = None,
    ) -> None:
        self.out_dir = out_dir
        self.fusion = fusion
        self.counts = counts
        self.georef = georef
        self.local_frame = local_frame
        self.config = config
        self.every = int(config.products.preview_every)
        self.log = log
        self.timer = timer or StageTimer()
        self.enabled = False
        self.finished = False  # the run writes its products: no more previews
        self.written = 0  # previews due by count so far (fused maps // every)
        self.due_at: int | None = None  # a preview is due once this many maps are fused (a pause)
        self.maps_previewed = 0  # fused maps drawn in the last preview
        self.not_before = 0.0  # monotonic time before which no preview starts (but a pause's)
        self.lock = threading.Lock()  # held while a preview is due or being written
        self.mosaic: Any = None  # what earlier previews drew, kept for the next
        self._thread: ThreadPoolExecutor | None = None

    def pause(self) -> None:
        """The stream paused: a preview is due once every map made before the pause is fused
        (the user may be waiting for the whole map so far: a landing, a battery change)."""
        with self.counts.lock:
            if self.enabled and self.counts.submitted > self.maps_previewed:
                self.due_at = self.counts.submitted

    def maybe_write(self) -> None:
        """Start a preview when one is due (called by whichever thread fused a map)."""
        if not self.enabled or self.every <= 0 or self.fusion is None or self.finished:
            return
        if not self.lock.acquire(blocking=False):
            return  # one is being written; it looks again when done
        with self.counts.lock:
            done = self.counts.done
            paused = self.due_at is not None and done >= self.due_at
            due = done // self.every
            if not paused and (due <= self.written or time.monotonic() < self.not_before):
                self.lock.release()
                return
            if paused:
                self.due_at = None
            self.written = due
            self.maps_previewed = done
        self._start()

    def _start(self) -> None:
        """Write a preview on the preview thread (started on first use); it releases
        :attr:`lock` when done."""
        if self._thread is None:
            self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="zedmap-preview")
        try:
            self._thread.submit(self._job)
        except RuntimeError:  # shut down: the run is finishing and writes its products
            self.lock.release()

    def _job(self) -> None:
        t = time.monotonic()
        try:
            self._write()
        finally:
            now = time.monotonic()
            self.not_before = now + PREVIEW_REST * (now - t)
            self.lock.release()
        self.maybe_write()  # one may have come due (a pause) while this one was written

    def _write(self) -> None:
        from ..products.preview import PreviewMosaic, write_previews

        if self.mosaic is None:
            self.mosaic = PreviewMosaic()
        t = time.monotonic()
        try:
            cloud = self.fusion.snapshot()
            paths = write_previews(self.out_dir, cloud, self.georef(), self.local_frame(), self.config,
                                   mosaic=self.mosaic)
        except Exception as exc:  # a preview must never stop a live flight
            logger.debug("preview failed", exc_info=True)
            self.log("preview_failed", level="warning", message=f"live preview failed ({type(exc).__name__}: {exc})")
            return
        self.timer.add("previews", time.monotonic() - t)
        self.log("preview_written", maps=self.counts.done, points=len(cloud), redraws=self.mosaic.redraws,
                 seconds=round(time.monotonic() - t, 3), paths=[str(p) for p in paths])

    def stop(self) -> None:
        """No more previews; wait for one being written (before the products are written)."""
        self.finished = True
        if self._thread is not None:
            self._thread.shutdown(wait=True)
