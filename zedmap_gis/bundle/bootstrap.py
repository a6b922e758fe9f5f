"""Ground level before the first bundle adjustment: two views and the GNSS baseline.

Used only when neither a flight height nor DJI's relative altitude is known
(EXIF altitudes are above sea level or above take-off, and the pipeline never
assumes which): the first two frames are matched, their relative pose comes
from the essential matrix, and the GNSS baseline gives the scale, so the
median tie-point depth gives the height above ground.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..flight import FlightState
from ..matching import FeatureStore, match_window
from ..model import CameraModel, Frame, Pose
from .triangulate import triangulate_tracks


def estimate_ground(flight: FlightState, store: FeatureStore, frames: dict[int, Frame], frame: Frame,
                    log: Callable[..., None]) -> None:
    """Try once, when ``frame`` needs it (:meth:`FlightState.needs_ground`), to set the flight's
    ground level from the first earlier frame with GNSS and ``frame``; logs the outcome."""
    if not flight.needs_ground(frame):
        return
    others = [f for f in frames.values() if f.position is not None and f.index != frame.index]
    if not others:
        return
    flight.ground_tried = True
    z = ground_from_pair(store, others[0], frame, flight.camera, log)
    if z is not None:
        flight.ground_z = z
        log("ground_estimate", source="two-view", ground_z=z)
    else:
        log("warning", level="warning", message=(
            "could not estimate the height above ground from the first frames: clusters "
            "grow to their length cap until bundle adjustment gives the ground level "
            "(give --flight-height to avoid this)"))


def ground_from_pair(
    store: FeatureStore,
    a: Frame,
    b: Frame,
    camera: CameraModel | None,
    log: Callable[..., None],
) -> float | None:
    """Ground elevation (local world z, metres) under frames ``a`` and ``b``, or ``None``."""
    if camera is None or a.position is None or b.position is None:
        return None
    baseline = float(np.linalg.norm(b.position - a.position))
    if baseline < 1.0:
        return None
    try:
        tracks, pairs, _ = match_window(store, store.matcher, [a, b], camera, threshold_px=1.0)
    except Exception as exc:
        log("ground_estimate_failed", reason=str(exc))
        return None
    pm = pairs.get((a.index, b.index)) or pairs.get((b.index, a.index))
    if pm is None or not getattr(pm, "ok", True) or len(pm.inliers) < 30:
        return None
    R = np.asarray(pm.R, float)
    t = np.asarray(pm.t, float).ravel()
    t = t / max(np.linalg.norm(t), 1e-12) * baseline
    frames = list(tracks.frames)
    kp = np.asarray(tracks.index)
    fa, fb = store.get(a), store.get(b)
    has = kp >= 0
    both = has.all(axis=1)
    if both.sum() < 30:
        return None
    ja, jb = frames.index(a.index), frames.index(b.index)
    rays = np.full((len(kp), 2, 2), np.nan)
    rays[both, 0] = camera.pixel_rays(fa.keypoints[kp[both, ja]])[:, :2]
    rays[both, 1] = camera.pixel_rays(fb.keypoints[kp[both, jb]])[:, :2]
    poses = [Pose(np.eye(3), np.zeros(3)), Pose(R, -R.T @ t)]
    X = triangulate_tracks(rays, np.column_stack([both, both]), poses)
    z = X[np.isfinite(X[:, 0]), 2]
    z = z[z > 0]
    if len(z) < 30:
        return None
    depth = float(np.median(z))  # along camera a's optical axis: ~ height for a nadir view
    return float(a.position[2] - depth)
