"""What a run did: wall-clock time per stage and the run's summary (``OUT/run_summary.json``)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..model import Cluster, Frame, LocalFrame, WindowResult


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
    (``depth.max_waiting``: ``cluster`` and ``superseded_by``, the cluster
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
    depth_not_made: list[dict[str, Any]] = field(default_factory=list)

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
            "depth_not_made": self.depth_not_made,
            "timings": self.timings,
            "cluster_timings": self.cluster_timings,
            "products": self.products,
            "seconds": round(self.seconds, 3),
            "frame": self.frame.to_dict() if self.frame else None,
            "metrics": self.metrics,
        }
