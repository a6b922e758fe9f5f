"""``watch``: frames as they appear in a folder (only finished writes).

A file counts as finished when it has an image suffix, is not hidden or a
temporary name, its size and modification time have not changed for
``settle_seconds``, and, for a JPEG, it ends with the end-of-image marker (a
copy that stalls half-way is never read too early). The source stops after ``idle_timeout`` seconds without a
new frame (0 = never) or when the process is interrupted.

A pause in the stream (no new frame, and no file written to, for
``pause_intervals`` times the median interval between the last frames'
arrivals, and at least ``pause_min_seconds``) is announced once by yielding
:data:`~zedmap_gis.stages.PAUSE`: the run maps its open cluster at once
instead of waiting for the idle timeout (the drone has landed, hovers or has
its battery changed); frames that come later go on in a new cluster.
"""

from __future__ import annotations

import itertools
import logging
import statistics
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zedmap_gis.errors import ZedmapError
from zedmap_gis.frames.exif import is_image_file
from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.stages import PAUSE, FrameSourceParams, Implementation, StreamPause

_TEMP_MARKERS = (".part", ".tmp", ".crdownload", ".partial", "~")

logger = logging.getLogger("zedmap_gis")


def jpeg_complete(path: Path) -> bool:
    """True when a JPEG file ends with its end-of-image marker (FF D9), padding allowed."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            tail = fh.read()
    except OSError:
        return False
    return b"\xff\xd9" in tail.rstrip(b"\x00\xff")[-64:] or tail.rstrip(b"\x00")[-2:] == b"\xff\xd9"


@dataclass
class WatchParams(FrameSourceParams):
    """``poll_seconds`` between folder scans; ``settle_seconds`` a file must stay
    unchanged to count as written; ``idle_timeout`` seconds without a new frame
    before the run ends (0 = until interrupted); a pause is announced after
    ``pause_intervals`` median frame intervals (over the last
    ``pause_history`` arrivals) without a new frame, and never before
    ``pause_min_seconds`` (0 intervals = never: the open cluster then waits for
    more frames or the end)."""

    poll_seconds: float = 0.5
    settle_seconds: float = 1.0
    idle_timeout: float = 60.0
    pause_intervals: float = 3.0
    pause_min_seconds: float = 5.0
    pause_history: int = 8

    def __post_init__(self) -> None:
        if self.pause_intervals < 0 or self.pause_min_seconds < 0:
            raise ValueError("pause_intervals and pause_min_seconds must be >= 0")
        if self.pause_history < 2:
            raise ValueError("pause_history must be at least 2 arrivals")


class WatchSource:
    """Polls a folder and yields each new, finished image once, oldest first.

    ``first_seen`` maps each yielded file's name to when the folder scan first
    saw it (``time.monotonic()`` seconds): its arrival, which the runner uses to
    tell a live stream from a folder that was full before the watch began.
    """

    def __init__(self, params: WatchParams, context: Any = None) -> None:
        self.params = params
        self.seen: set[str] = set()
        self.first_seen: dict[str, float] = {}

    @staticmethod
    def _candidate(p: Path) -> bool:
        name = p.name.lower()
        return p.is_file() and is_image_file(p) and not any(m in name for m in _TEMP_MARKERS)

    def pause_after(self, arrivals: Sequence[float]) -> float | None:
        """Seconds without a new frame that make a pause, from the monotonic arrival times
        (seconds) of the frames so far; ``None`` when pauses are off or no frame came yet."""
        p = self.params
        if p.pause_intervals <= 0 or not arrivals:
            return None
        recent = list(arrivals)[-p.pause_history:]
        gaps = [b - a for a, b in itertools.pairwise(recent)]
        interval = statistics.median(gaps) if gaps else 0.0
        return max(p.pause_min_seconds, p.pause_intervals * interval)

    def paths(self, root: Path) -> Iterator[Path | StreamPause]:
        root = Path(root)
        if not root.is_dir():
            raise ZedmapError("folder to watch not found", root)
        pending: dict[str, tuple[int, float, float]] = {}  # name -> (size, mtime, since)
        last_new = time.monotonic()
        # When the last yielded frames were first seen (monotonic s).
        arrivals: deque[float] = deque(maxlen=self.params.pause_history)
        paused = False
        while True:
            now = time.monotonic()
            ready = []
            for p in root.iterdir():
                if p.name in self.seen or not self._candidate(p):
                    continue
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                sig = (st.st_size, st.st_mtime)
                prev = pending.get(p.name)
                if prev is None or prev[:2] != sig:
                    pending[p.name] = (*sig, now)
                elif now - prev[2] >= self.params.settle_seconds and st.st_size > 0:
                    if p.suffix.lower() in (".jpg", ".jpeg") and not jpeg_complete(p):
                        continue  # still being written (or truncated): wait
                    ready.append((st.st_mtime, p.name, p))
            for _, name, p in sorted(ready):
                self.seen.add(name)
                arrivals.append(pending.pop(name)[2])
                self.first_seen[name] = arrivals[-1]
                last_new = time.monotonic()
                paused = False
                yield p
            pause_after = self.pause_after(arrivals)
            now = time.monotonic()
            if (not paused and pause_after is not None and now - last_new >= pause_after
                    and all(now - since >= pause_after for _, _, since in pending.values())):
                # Nothing new, and nothing written to for as long: the stream has paused.
                paused = True
                yield PAUSE
            if self.params.idle_timeout > 0 and time.monotonic() - last_new > self.params.idle_timeout:
                for name in sorted(pending):
                    logger.warning("%s: never finished writing (no JPEG end marker): not processed",
                                   root / name)
                return
            time.sleep(self.params.poll_seconds)


@hookimpl
def zedmap_gis_frame_sources() -> list[Implementation]:
    return [
        Implementation(
            name="watch",
            stage="frame_source",
            factory=WatchSource,
            params=WatchParams,
            summary="New images as they are written into a folder (live flights).",
        )
    ]
