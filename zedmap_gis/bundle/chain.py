"""The pose chain across windows: what one window hands the next (paper 3.2).

A local map of recent tie-points (model frame, metres) and, for each recently
adjusted frame, its pose and a lookup from its keypoints to map points. The
next window takes its pose anchors from these frames and carries their
tie-points over, which fixes its scale and orientation. Memory stays bounded:
only the newest ``keep_frames`` frames (and their features) are kept.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..matching import FeatureStore
from ..model import Pose
from .final import WindowTracks


def pairs_to_match(window: list[int], anchors: list[int]) -> list[tuple[int, int]]:
    """Every pair of window frames, and each anchor frame with the two window frames
    nearest to it in the stream (anchor-anchor pairs add nothing: both are fixed)."""
    out = [(a, b) for i, a in enumerate(window) for b in window[i + 1:]]
    for a in anchors:
        for w in sorted(window, key=lambda f: abs(f - a))[:2]:
            out.append((a, w))
    return out


class Chain:
    """Recent tie-points and poses of the adjusted frames, handed from window to window.

    ``track_log``: when a list, every solved window's tie-points are appended
    (full-resolution pixels) for a flight-level adjustment
    (:mod:`zedmap_gis.bundle.flight_adjust`); ``None`` keeps nothing (it grows
    with the flight).
    """

    def __init__(self, store: FeatureStore, keep_frames: int = 12, track_log: list[WindowTracks] | None = None) -> None:
        self.store = store
        self.keep_frames = keep_frames
        self.track_log = track_log
        self.map_xyz = np.zeros((0, 3))
        self.kp_pid: dict[int, np.ndarray] = {}  # frame -> keypoint index -> map point id (-1 = none)
        self.posed: dict[int, Pose] = {}  # frame -> pose (model frame)

    def reset(self) -> None:
        """Forget every frame and tie-point (a new segment: the old model frame does not apply)."""
        self.map_xyz = np.zeros((0, 3))
        self.kp_pid.clear()
        self.posed.clear()

    def choose_anchors(self, window: list[int], target: np.ndarray | None, m: int, has_previous: bool) -> list[int]:
        """Pose anchors: the ``m`` adjusted frames nearest to the window.

        Candidates are the recently adjusted frames whose tie-points are kept;
        nearest means the horizontal distance from the candidate's centre to
        ``target`` (the window's middle frame's GNSS position in the model
        frame, or the last adjusted frame when ``None``). Along a straight strip
        these are the last frames of the previous window; after a turn they
        include the side-neighbours on the previous strip. The chain's newest
        frame is always among them.
        """
        cands = [f for f in self.posed if f not in window and f in self.kp_pid]
        if m <= 0 or not cands or not has_previous:
            return []
        if target is None:
            target = self.posed[max(self.posed)].C
        last = max(self.posed)
        d = {f: float(np.hypot(*(self.posed[f].C[:2] - target[:2]))) for f in cands}
        chosen = sorted(cands, key=lambda f: d[f])[:m]
        if last in cands and last not in chosen:
            chosen[-1] = last
        return sorted(chosen)

    def carried_points(self, track_frames: list[int], kp_idx: np.ndarray, anchors: list[int]) -> np.ndarray:
        """Model-frame positions (T, 3) of the tracks that are map points of an anchor frame
        (NaN for the others); the first anchor frame that has a track's point wins."""
        T = len(kp_idx)
        has = kp_idx >= 0
        carried = np.full((T, 3), np.nan)
        for j, f in enumerate(track_frames):
            lut = self.kp_pid.get(f)
            if f not in anchors or lut is None:
                continue
            m = has[:, j] & ~np.isfinite(carried[:, 0])
            m &= kp_idx[:, j] < len(lut)
            pid = np.full(T, -1)
            pid[m] = lut[kp_idx[m, j]]
            ok = pid >= 0
            carried[ok] = self.map_xyz[pid[ok]]
        return carried

    def remember(
        self,
        track_frames: list[int],
        kp_rows: np.ndarray,
        points: np.ndarray,
        carried: np.ndarray,
        anchors: list[int],
        feats: dict[int, Any],
        poses: dict[int, Pose],
        window: list[int],
    ) -> None:
        """Add a solved window's tie-points to the map and forget old frames.

        ``kp_rows`` (N, F) keypoint indices of the N adjusted points in the
        ``track_frames``; ``carried`` (N, 3) NaN for new points. Re-adjusted
        carried points move; new ones get ids; frames beyond the newest
        ``keep_frames`` lose their tie-points and features.
        """
        if self.track_log is not None:
            self._log_tracks(track_frames, kp_rows, points, feats, poses)
        carried_ok = np.isfinite(carried[:, 0])
        gid = np.full(len(points), -1)
        # A carried point keeps its id (found through any anchor frame's lookup).
        for j, f in enumerate(track_frames):
            lut = self.kp_pid.get(f)
            if lut is None or f not in anchors:
                continue
            rows = kp_rows[:, j]
            sel = carried_ok & (gid < 0) & (rows >= 0) & (rows < len(lut))
            gid[sel] = lut[rows[sel]]
        new = gid < 0
        self.map_xyz[gid[~new]] = points[~new]
        start = len(self.map_xyz)
        gid[new] = start + np.arange(int(new.sum()))
        self.map_xyz = np.vstack([self.map_xyz, points[new]])
        for j, f in enumerate(track_frames):
            n_kp = len(feats[f].keypoints)
            lut = self.kp_pid.get(f)
            if lut is None or len(lut) != n_kp:
                lut = np.full(n_kp, -1)
            rows = kp_rows[:, j]
            ok = rows >= 0
            lut[rows[ok]] = gid[ok]
            self.kp_pid[f] = lut
        for f, p in poses.items():
            self.posed[f] = p
        self._forget(max(window))

    def _log_tracks(self, track_frames: list[int], kp_rows: np.ndarray, points: np.ndarray,
                    feats: dict[int, Any], poses: dict[int, Pose]) -> None:
        t_idx, j_idx = np.nonzero(kp_rows >= 0)
        uv = np.empty((len(t_idx), 2))
        for j, f in enumerate(track_frames):
            sel = j_idx == j
            uv[sel] = feats[f].keypoints[kp_rows[t_idx[sel], j]]
        self.track_log.append(WindowTracks(
            obs_frame=np.asarray(track_frames, dtype=np.int64)[j_idx], obs_point=t_idx.astype(np.int64),
            obs_uv=uv, points=np.array(points, dtype=float, copy=True), poses=dict(poses),
            scale=self.store.scales_of(track_frames[0]),
        ))

    def _forget(self, newest: int) -> None:
        """Keep the newest frames' tie-points and features only (and frames not yet windowed)."""
        recent = sorted(self.posed)[-self.keep_frames:]
        for f in list(self.posed):
            if f not in recent:
                self.posed.pop(f, None)
                self.kp_pid.pop(f, None)
        self.store.keep_only(set(self.kp_pid) | {i for i in self.store.cached() if i > newest})
        used = np.unique(np.concatenate([lut[lut >= 0] for lut in self.kp_pid.values()]))
        remap = np.full(len(self.map_xyz), -1)
        remap[used] = np.arange(len(used))
        self.map_xyz = self.map_xyz[used]
        for lut in self.kp_pid.values():
            ok = lut >= 0
            lut[ok] = remap[lut[ok]]
