"""Depth maps that contradict what is already known are not fused.

First the pixels whose heights lie far outside its window's tie-points'
(:func:`trim_to_ground`: stereo failures) are dropped; then two checks
before the map is fused: against its own anchors (the
bundle-adjusted tie-points it was guided by: a map whose depths disagree
with them by more than ``depth.max_anchor_error`` of the depth is broken),
and against the maps fused so far (a coarse grid of their heights: a map
lying more than ``depth.max_map_offset_m`` above or below it where they
overlap is a whole map metres off). The grid lies in the model frame, where
the maps are fused, levelled once by the running georeference at the first
map: a georeference that changes as the flight goes on (it is poorly
determined by the first frames) does not move maps already checked. Heights come from a
subsample of each map's pixels (every ``stride``-th pixel each way).
"""

from __future__ import annotations

import threading

import numpy as np

from ..georef import Similarity
from ..model import Anchors, DepthMap, pixel_ray_grid

#: Fewest overlapping grid cells for the map-to-map check to say anything.
MIN_OVERLAP_CELLS = 20


def map_points(depth: DepthMap, stride: int = 8) -> np.ndarray:
    """Model-frame points (N, 3, metres) of every ``stride``-th valid pixel of a depth map."""
    rays = pixel_ray_grid(depth.camera)[::stride, ::stride]  # (h, w, 3), z = 1
    z = np.asarray(depth.depth, dtype=np.float64)[::stride, ::stride]
    ok = np.isfinite(z) & (z > 0)
    cam = rays[ok] * z[ok, None]  # camera frame
    return cam @ depth.pose.R + depth.pose.C  # camera-to-world: R^T x + C, row-wise


def anchor_error(depth: DepthMap, anchors: Anchors) -> tuple[float, int]:
    """Median relative depth error |map - anchor| / anchor at the anchors' pixels (nearest
    pixel; the anchors at the map's resolution), and how many anchors fell on valid pixels."""
    if len(anchors) == 0:
        return 0.0, 0
    h, w = depth.depth.shape
    u = np.clip(np.round(anchors.uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(anchors.uv[:, 1]).astype(int), 0, h - 1)
    d = np.asarray(depth.depth, dtype=np.float64)[v, u]
    ok = np.isfinite(d) & (d > 0) & (anchors.depth > 0)
    if not ok.any():
        return 0.0, 0
    return float(np.median(np.abs(d[ok] - anchors.depth[ok]) / anchors.depth[ok])), int(ok.sum())


def trim_to_ground(depth: DepthMap, points: np.ndarray, georef: Similarity, margin: float = 0.25,
                   floor_m: float = 15.0) -> int:
    """Drop (NaN) the pixels of ``depth`` whose height lies far outside the heights of its
    window's tie-points ``points`` (model frame, metres): below their 1st or above their 99th
    percentile by more than ``margin`` x the map's median depth (at least ``floor_m`` metres;
    heights in the project frame). Such pixels are stereo failures (a height kilometres below
    the ground), not terrain. Returns how many were dropped."""
    if len(points) < 10:
        return 0
    d = np.asarray(depth.depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return 0
    lo, hi = np.percentile(georef.apply(points)[:, 2], [1.0, 99.0])
    m = max(floor_m, margin * float(np.median(d[ok])) * georef.s)
    cam = pixel_ray_grid(depth.camera)[ok] * d[ok, None]
    z = georef.apply(cam @ depth.pose.R + depth.pose.C)[:, 2]
    bad = (z < lo - m) | (z > hi + m)
    if bad.any():
        rows, cols = np.nonzero(ok)
        depth.depth = np.array(depth.depth, copy=True)
        depth.depth[rows[bad], cols[bad]] = np.nan
        if depth.confidence is not None:
            depth.confidence = np.array(depth.confidence, copy=True)
            depth.confidence[rows[bad], cols[bad]] = 0.0
    return int(bad.sum())


def level_axes(georef: Similarity) -> np.ndarray:
    """(3, 3) columns: two horizontal axes and up, in the model frame, scaled to metres
    (``points @ axes`` gives levelled coordinates), from the similarity model -> project."""
    R = np.asarray(georef.R, dtype=float)
    return R.T * float(georef.s)  # column j: the model direction of project axis j, times s


class MapConsistency:
    """The checks, and the coarse height grid of the maps accepted so far (thread-safe).

    ``max_offset_m``: the largest median height difference (metres) to the maps so
    far; ``max_anchor_error``: the largest median relative disagreement with the
    anchors (0 turns a check off). The grid's cell is 20 ground sampling distances
    of the first map (at least 1 m).
    """

    def __init__(self, max_offset_m: float = 5.0, max_anchor_error: float = 0.10, stride: int = 8) -> None:
        self.max_offset_m = max_offset_m
        self.max_anchor_error = max_anchor_error
        self.stride = stride
        self.cell: float | None = None
        self._axes: np.ndarray | None = None  # model -> levelled metres (3 x 3: east-ish, north-ish, up)
        self._sum: dict[tuple[int, int], float] = {}
        self._count: dict[tuple[int, int], int] = {}
        self._lock = threading.Lock()

    def check(self, depth: DepthMap, anchors: Anchors | None, georef: Similarity) -> str | None:
        """Why ``depth`` must not be fused, or ``None`` (it is then added to the grid)."""
        if anchors is not None and self.max_anchor_error > 0:
            err, n = anchor_error(depth, anchors)
            if n >= 10 and err > self.max_anchor_error:
                return (f"its depths disagree with its {n} anchors by {100 * err:.0f} % (median; "
                        f"limit {100 * self.max_anchor_error:g} %)")
        pts = map_points(depth, self.stride)
        if len(pts) == 0:
            return None
        with self._lock:
            if self._axes is None:
                self._axes = level_axes(georef)
            world = pts @ self._axes
            if self.cell is None:
                gsd = float(np.median(np.asarray(depth.depth)[np.isfinite(depth.depth)])) * georef.s / depth.camera.fx
                self.cell = max(1.0, 20.0 * gsd) if np.isfinite(gsd) else 1.0
            cells, heights = self._cell_heights(world)
            offset, n = self._offset(cells, heights)
            if self.max_offset_m > 0 and n >= MIN_OVERLAP_CELLS and abs(offset) > self.max_offset_m:
                where = "above" if offset > 0 else "below"
                return (f"it lies {abs(offset):.1f} m {where} the maps fused so far over {n} grid cells "
                        f"(limit {self.max_offset_m:g} m)")
            for c, z in zip(cells, heights):
                self._sum[c] = self._sum.get(c, 0.0) + z
                self._count[c] = self._count.get(c, 0) + 1
        return None

    def _cell_heights(self, world: np.ndarray) -> tuple[list[tuple[int, int]], np.ndarray]:
        """The map's median height (metres) in each grid cell it covers."""
        ij = np.floor(world[:, :2] / self.cell).astype(np.int64)
        order = np.lexsort((ij[:, 1], ij[:, 0]))
        ij, z = ij[order], world[order, 2]
        starts = np.flatnonzero(np.r_[True, np.any(np.diff(ij, axis=0) != 0, axis=1)])
        meds = np.array([np.median(part) for part in np.split(z, starts[1:])])
        return [tuple(map(int, ij[s])) for s in starts], meds

    def _offset(self, cells: list[tuple[int, int]], heights: np.ndarray) -> tuple[float, int]:
        """Median of (this map - the maps so far) over the cells both cover, and their count."""
        d = [z - self._sum[c] / self._count[c] for c, z in zip(cells, heights) if c in self._count]
        return (float(np.median(d)), len(d)) if d else (0.0, 0)
