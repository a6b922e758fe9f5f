"""The run's fuser behind one lock: the depth worker integrates maps while previews take snapshots."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from ..model import CloudChunks, DepthMap, PointCloud


class Fusion:
    """One fuser (``fuser`` stage), made by ``create()``; thread-safe."""

    def __init__(self, create: Callable[[], Any]) -> None:
        self._create = create
        self.fuser: Any = create()
        self.lock = threading.Lock()

    def integrate(self, depth: DepthMap) -> float:
        """Fuse one depth map; returns the seconds it took."""
        t = time.monotonic()
        with self.lock:
            self.fuser.integrate(depth)
        return time.monotonic() - t

    def snapshot(self) -> PointCloud | CloudChunks:
        """The cloud fused so far (model frame), for a live preview."""
        with self.lock:
            return self.fuser.snapshot()

    def finalize(self) -> PointCloud | CloudChunks:
        """The final cloud (model frame)."""
        with self.lock:
            return self.fuser.finalize()

    def restart(self) -> None:
        """A new, empty fuser (to fuse the maps again after a final adjustment); the old
        volume is released before the new one is built."""
        with self.lock:
            self.fuser = None
            self.fuser = self._create()
