"""Overlap-aware clustering of a frame stream (paper section 3.2).

With GNSS, each frame's ground footprint is a polygon from its position,
height above ground, heading, attitude and intrinsics. Frames join the open
cluster while their footprint still overlaps the cluster's *first* frame by
at least ``min_overlap`` (fraction of the first footprint's area); the first
frame that falls below closes the cluster and opens the next one. Without
GNSS, clusters are fixed triples. The bundle-adjustment window of a cluster of
``L`` frames is its middle frame ``m = floor(L / 2)`` and its two neighbours.

A turn of the flight (the direction of travel changes by more than
``max_turn_deg`` from the cluster's) also closes the cluster: the frames of
the next strip overlap the previous strip's sideways, but a BA window across
a turn would mix two strips. A strip's short tail (one or two frames
after the last overlap closure) joins the cluster before it. Clusters are
emitted as soon as they are complete (:meth:`Clusterer.push`), at most two
frames later, never at the end of the stream. A live stream that pauses (no
new frame for a while: the drone lands, hovers or changes battery) closes
the open cluster at once (:meth:`Clusterer.pause`) instead of waiting for
frames that may never come.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon

from .flight import FlightState
from .geometry import rotation_from_ypr
from .model import CameraModel, Cluster, Frame


def ba_window(frames: list[int]) -> tuple[list[int], int]:
    """The BA window (middle and its neighbours) and the middle frame of a cluster."""
    m = len(frames) // 2
    lo, hi = max(0, m - 1), min(len(frames), m + 2)
    return frames[lo:hi], frames[m]


def footprint(
    center: np.ndarray,
    height_above_ground: float,
    camera: CameraModel,
    yaw_deg: float,
    pitch_deg: float = -90.0,
    roll_deg: float = 0.0,
    max_range_factor: float = 20.0,
    samples_per_edge: int = 4,
) -> Polygon:
    """Ground footprint of a camera as a polygon (world metres).

    ``center`` is the camera centre (world, metres), the ground a horizontal
    plane ``height_above_ground`` metres below it. Rays along the image border
    (``samples_per_edge`` per side, so lens distortion and tilt bend the edges
    correctly) are intersected with that plane; rays that miss the ground or
    hit it farther than ``max_range_factor`` times the height are clipped.
    """
    if height_above_ground <= 0:
        raise ValueError("height above ground must be positive")
    w, h = camera.width, camera.height
    t = np.linspace(0.0, 1.0, samples_per_edge, endpoint=False)
    top = np.column_stack([t * (w - 1), np.zeros_like(t)])
    right = np.column_stack([np.full_like(t, w - 1), t * (h - 1)])
    bottom = np.column_stack([(1 - t) * (w - 1), np.full_like(t, h - 1)])
    left = np.column_stack([np.zeros_like(t), (1 - t) * (h - 1)])
    uv = np.vstack([top, right, bottom, left])
    rays_cam = camera.pixel_rays(uv)
    R = rotation_from_ypr(yaw_deg, pitch_deg, roll_deg)
    rays = rays_cam @ R  # camera to world: R^T x, row-wise
    down = -rays[:, 2]
    max_range = max_range_factor * height_above_ground
    dist = np.where(down > 1e-6, height_above_ground / np.maximum(down, 1e-6), np.inf)
    horiz = np.linalg.norm(rays[:, :2], axis=1)
    # Clip: the ground distance along the ray's horizontal direction.
    ground_xy = rays[:, :2] * np.minimum(dist, max_range / np.maximum(horiz, 1e-9))[:, None]
    pts = np.asarray(center[:2], dtype=float) + ground_xy
    poly = Polygon(pts)
    if not poly.is_valid:
        poly = poly.buffer(0)
    return poly


def overlap_fraction(first: Polygon, other: Polygon) -> float:
    """Area of the intersection as a fraction of ``first``'s area."""
    if first.is_empty or first.area <= 0:
        return 0.0
    return float(first.intersection(other).area / first.area)


@dataclass
class FootprintInput:
    """What the clusterer needs to know about one frame to compute its footprint."""

    index: int
    center: np.ndarray | None  # world metres, None without GNSS
    camera: CameraModel
    yaw: float | None
    pitch: float
    roll: float


class Clusterer:
    """Streaming clusterer. Feed frames with :meth:`push`; call :meth:`flush` at the end.

    ``flight`` gives each frame's height above ground (metres) and heading
    (:class:`~zedmap_gis.flight.FlightState`; bundle adjustment fills in the
    ground level and the camera's yaw relative to the direction of travel).
    ``hold_for_tail`` (default) holds an overlap closure until the next cluster
    has three frames, so that a strip's short tail can join it; without it,
    every cluster is emitted as it closes. ``max_frames`` caps a cluster's
    length (below 3 clusters are never held). ``live``: live windows, every
    frame after a first pair is emitted as its own cluster on arrival.
    """

    def __init__(
        self,
        flight: FlightState,
        min_overlap: float = 0.10,
        mode: str = "auto",
        max_frames: int = 15,
        max_turn_deg: float = 45.0,
        hold_for_tail: bool = True,
        live: bool = False,
    ) -> None:
        self.flight = flight
        self.min_overlap = min_overlap
        self.mode = mode
        self.max_frames = 1 if live else max(1, max_frames)
        self.max_turn_deg = max_turn_deg
        self.hold_for_tail = hold_for_tail
        self._cluster_dir: np.ndarray | None = None
        self._open: list[Frame] = []
        self._first_fp: Polygon | None = None
        self._fps: dict[int, Polygon] = {}
        self._overlaps: dict[int, float] = {}
        self._prev: Frame | None = None
        self._pending_first: Frame | None = None
        self._held: Cluster | None = None
        self._next_id = 0

    # -- geometry ---------------------------------------------------------
    def frame_footprint(self, frame: Frame, prev: Frame | None, nxt: Frame | None = None) -> Polygon | None:
        """Footprint of ``frame`` or ``None`` when position/height/heading are unknown."""
        if frame.position is None or frame.camera is None:
            return None
        h = self.flight.height_above_ground(frame)
        yaw = self.flight.heading(frame, prev, nxt)
        if h is None or h <= 0 or yaw is None:
            return None
        pitch, roll = -90.0, 0.0
        if frame.gimbal is not None:
            pitch, roll = frame.gimbal.pitch, frame.gimbal.roll
            if pitch > -30.0:  # not a mapping attitude: assume nadir rather than the horizon
                pitch = -90.0
        return footprint(frame.position, h, frame.camera, yaw, pitch, roll)

    # -- stream -----------------------------------------------------------
    def uses_footprints(self, frame: Frame) -> bool:
        """Whether ``frame`` is clustered by footprint overlap (it then needs a height above ground)."""
        return self._use_overlap(frame)

    def _use_overlap(self, frame: Frame) -> bool:
        if self.mode == "triples":
            return False
        if self.mode == "overlap":
            return True
        return frame.position is not None

    def _close(self, reason: str) -> Cluster | None:
        if not self._open:
            return None
        idx = [f.index for f in self._open]
        window, middle = ba_window(idx)
        cluster = Cluster(
            id=-1,  # numbered when emitted (a short strip tail may still be merged)
            frames=idx,
            window=window,
            middle=middle,
            reason=reason,
            footprints={i: self._fps[i] for i in idx if i in self._fps},
            overlaps={i: self._overlaps[i] for i in idx if i in self._overlaps},
        )
        self._open = []
        self._first_fp = None
        if reason == "turn":
            self._cluster_dir = None  # the next cluster sets its own direction of travel
        return cluster

    def _emit(self, cluster: Cluster) -> Cluster:
        cluster.id = self._next_id
        self._next_id += 1
        return cluster

    def _merge(self, head: Cluster, tail: Cluster) -> Cluster:
        """A strip's short tail joined to the cluster before it (one cluster per strip end)."""
        frames = head.frames + tail.frames
        window, middle = ba_window(frames)
        first = head.footprints.get(head.frames[0])
        overlaps = dict(head.overlaps)
        for i in tail.frames:
            fp = tail.footprints.get(i)
            if first is not None and fp is not None:
                overlaps[i] = overlap_fraction(first, fp)
        return Cluster(
            id=-1, frames=frames, window=window, middle=middle, reason=f"{head.reason}+{tail.reason}",
            footprints={**head.footprints, **tail.footprints}, overlaps=overlaps,
        )

    def _closed(self, cluster: Cluster | None) -> list[Cluster]:
        """Route a closed cluster: hold overlap closures until the strip is seen to go on.

        A cluster closed on overlap is held back until the next one has three
        frames. If instead the strip ends (a turn, or the end of the stream)
        while the next cluster has fewer than three frames, that short tail is
        merged into the held cluster: a strip end never becomes a one- or
        two-frame window without neighbours ahead. Emission is delayed by at
        most two frames. Without ``hold_for_tail`` every cluster is emitted as
        it closes, a short tail too.
        """
        out: list[Cluster] = []
        if cluster is None:
            return out
        if cluster.reason in ("overlap", "max_frames"):
            if not self.hold_for_tail or self.max_frames < 3:
                return [self._emit(cluster)]
            if self._held is not None:
                out.append(self._emit(self._held))
            self._held = cluster
            return out
        if self._held is not None and len(cluster.frames) < 3:
            out.append(self._emit(self._merge(self._held, cluster)))
            self._held = None
            return out
        if self._held is not None:
            out.append(self._emit(self._held))
            self._held = None
        out.append(self._emit(cluster))
        return out

    def _release_held(self) -> list[Cluster]:
        if self._held is not None and len(self._open) >= 3:
            held, self._held = self._held, None
            return [self._emit(held)]
        return []

    @staticmethod
    def _step(a: Frame | None, b: Frame) -> np.ndarray | None:
        """Unit direction of travel from ``a`` to ``b`` (None when unknown or hovering)."""
        if a is None or a.position is None or b.position is None:
            return None
        d = np.asarray(b.position[:2], float) - np.asarray(a.position[:2], float)
        n = float(np.hypot(*d))
        return d / n if n > 0.5 else None

    def _turned(self, frame: Frame) -> bool:
        """True when ``frame`` leaves the direction of travel of the open cluster.

        A cluster closed by overlap passes its direction on to the next one (the
        drone flies on along the strip), so a turn right after such a closure is
        still seen.
        """
        if not self._open:
            return False
        step = self._step(self._open[-1], frame)
        if step is None:
            return False
        if self._cluster_dir is None:
            self._cluster_dir = step
            return False
        cos = float(np.clip(np.dot(step, self._cluster_dir), -1.0, 1.0))
        return bool(np.degrees(np.arccos(cos)) > self.max_turn_deg)

    def push(self, frame: Frame) -> list[Cluster]:
        """Add the next frame; returns the clusters that this frame closed (0 or 1)."""
        out: list[Cluster] = []
        if not self._use_overlap(frame):
            self._open.append(frame)
            self._prev = frame
            if len(self._open) >= min(3, self._cap()):
                out.extend(self._closed(self._close("triple" if len(self._open) == 3 else "max_frames")))
            return out

        fp = self.frame_footprint(frame, self._prev)
        if fp is None and self._prev is None:
            # First frame without metadata heading: wait for the next one.
            self._pending_first = frame
            self._prev = frame
            return out
        if self._pending_first is not None:
            first = self._pending_first
            self._pending_first = None
            fp_first = self.frame_footprint(first, None, frame)
            out.extend(self._add(first, fp_first))
            fp = self.frame_footprint(frame, first)
        out.extend(self._add(frame, fp))
        self._prev = frame
        return out

    def _add(self, frame: Frame, fp: Polygon | None) -> list[Cluster]:
        out: list[Cluster] = []
        if fp is not None:
            self._fps[frame.index] = fp
        if not self._open:
            self._open = [frame]
            self._first_fp = fp
            self._overlaps[frame.index] = 1.0
            return self._at_cap(out)
        if fp is None or self._first_fp is None:
            ov = None  # unknown: keep growing until the length cap
        else:
            ov = overlap_fraction(self._first_fp, fp)
            self._overlaps[frame.index] = ov
        turned = self._turned(frame)
        if turned or (ov is not None and ov < self.min_overlap):
            out.extend(self._closed(self._close("turn" if turned else "overlap")))
            self._open = [frame]
            self._first_fp = fp
            self._overlaps[frame.index] = 1.0
            return self._at_cap(out)
        self._open.append(frame)
        out.extend(self._release_held())
        return self._at_cap(out)

    def _cap(self) -> int:
        """The length at which the open cluster closes. With live windows (a cap of one
        frame) the first cluster still takes two: a window of one frame needs the pose
        anchors of an earlier one."""
        return self.max_frames if self._next_id > 0 else max(2, self.max_frames)

    def _at_cap(self, out: list[Cluster]) -> list[Cluster]:
        if len(self._open) >= self._cap():
            out.extend(self._closed(self._close("max_frames")))
        return out

    def pause(self, reason: str = "pause") -> list[Cluster]:
        """Close the open cluster now: the stream has paused (``"pause"``) or ended (``"end"``).

        Handled like the end of a strip: a held overlap closure is emitted,
        with the open cluster merged into it when that has fewer than three
        frames. A frame that comes after a pause opens a new cluster, with its
        own direction of travel and, without a heading in its metadata, a
        heading from the frames after the pause (the drone may go on elsewhere).
        """
        out: list[Cluster] = []
        if self._pending_first is not None:
            out.extend(self._add(self._pending_first, None))
            self._pending_first = None
        out.extend(self._closed(self._close(reason)))
        if self._held is not None:
            out.append(self._emit(self._held))
            self._held = None
        self._cluster_dir = None
        self._prev = None  # the track from the frame before the pause says nothing of the next
        return out

    def flush(self) -> list[Cluster]:
        """Close the open cluster at the end of the stream."""
        return self.pause("end")
