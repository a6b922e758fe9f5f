"""Initial poses and points of a window, before its bundle adjustment.

Either from the pose anchors (PnP against the tie-points carried over from the
previous window, which carries scale and orientation over), or, for the first
window or after a break in the chain, from the best-verified pair's relative
pose moved into the model frame by GNSS and gravity (or, without GNSS, nadir,
north-up and the flight height). Frames PnP cannot place get a metadata pose.
All poses are world-to-camera rotations with centres, model frame, metres.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from ..flight import FlightState
from ..geometry import rotation_from_ypr
from ..georef import Georeferencer, GeorefObservation, Similarity, estimate_similarity
from ..georef.priors import has_mapping_gimbal
from ..model import Frame, Pose
from .triangulate import triangulate_tracks


def metadata_pose(frame: Frame, heading: float | None, center: np.ndarray) -> Pose:
    """Pose from metadata alone: ``center`` (model metres) and gimbal/heading attitude."""
    yaw = heading if heading is not None else 0.0
    pitch, roll = -90.0, 0.0
    if has_mapping_gimbal(frame):
        pitch, roll = frame.gimbal.pitch, frame.gimbal.roll
    return Pose(R=rotation_from_ypr(yaw, pitch, roll), C=np.asarray(center, dtype=float))


def metadata_pose_of(frame: Frame, frames: dict[int, Frame], flight: FlightState,
                     georef: Georeferencer) -> Pose | None:
    """A frame's metadata pose at its GNSS fix mapped into the model frame (``None`` without GNSS)."""
    g = georef.gnss_in_model(frame)
    if g is None:
        return None
    heading = flight.heading(frame, frames.get(frame.index - 1), frames.get(frame.index + 1))
    return metadata_pose(frame, heading, g)


def _two_view_seed(track_frames: list[int], pairs: dict[tuple[int, int], Any],
                   min_pairs: int) -> dict[int, Pose] | None:
    """The best-verified pair as a unit-baseline reconstruction (its first camera at the origin)."""
    col = set(track_frames)
    best, best_n = None, 0
    for (a, b), pm in pairs.items():
        n = len(pm.inliers) if getattr(pm, "ok", True) else 0
        if n > best_n and a in col and b in col:
            best, best_n = (a, b), n
    if best is None or best_n < min_pairs:
        return None
    a, b = best
    pm = pairs[best]
    Rab, tab = np.asarray(pm.R, float), np.asarray(pm.t, float).ravel()
    tab = tab / max(np.linalg.norm(tab), 1e-12)
    return {a: Pose(R=np.eye(3), C=np.zeros(3)), b: Pose(R=Rab, C=-Rab.T @ tab)}


def _pnp_loop(track_frames: list[int], frames: dict[int, Frame], rays: np.ndarray, has: np.ndarray,
              poses: dict[int, Pose], points: np.ndarray) -> None:
    """Add frames one at a time by PnP on the points triangulated so far (in place)."""
    col = {f: j for j, f in enumerate(track_frames)}
    for _ in range(has.shape[1]):
        pose_list = [poses.get(f) for f in track_frames]
        known = np.array([p is not None for p in pose_list])
        tri = triangulate_tracks(rays, has & known[None, :], pose_list)
        new = ~np.isfinite(points[:, 0]) & np.isfinite(tri[:, 0])
        points[new] = tri[new]
        todo = [f for f in track_frames if f not in poses]
        if not todo:
            break
        best_f, best_m = None, 0
        for f in todo:
            m = has[:, col[f]] & np.isfinite(points[:, 0])
            if m.sum() > best_m:
                best_f, best_m = f, int(m.sum())
        if best_f is None or best_m < 12:
            break
        j = col[best_f]
        m = has[:, j] & np.isfinite(points[:, 0])
        obj = points[m].astype(np.float64)
        img = rays[m, j].astype(np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, np.eye(3), None, reprojectionError=2.0 / frames[best_f].camera.fx
            if frames[best_f].camera else 1e-3,
            iterationsCount=200, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < 8:
            break
        inl = inl.ravel()
        ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], np.eye(3), None, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        R, _ = cv2.Rodrigues(rvec)
        poses[best_f] = Pose(R=R, C=(-R.T @ tvec).ravel())


def initialise_window(
    track_frames: list[int],
    frames: dict[int, Frame],
    rays: np.ndarray,
    has: np.ndarray,
    pairs: dict[tuple[int, int], Any],
    poses: dict[int, Pose],
    carried: np.ndarray,
    two_view: bool,
    min_inliers: int,
    flight: FlightState,
    georef: Georeferencer,
) -> tuple[dict[int, Pose] | None, np.ndarray]:
    """Initial poses and points (T, 3) of a window: seed (the anchors' ``poses``, or with
    ``two_view`` the best pair), then PnP + triangulation; ``(None, points)`` on failure.

    ``rays`` (T, F, 2) normalised image coordinates of the tracks in ``track_frames``,
    ``has`` (T, F) which are observed, ``carried`` (T, 3) the carried tie-points (NaN
    for new ones), kept as they are.
    """
    points = carried.copy()
    if two_view:
        poses = _two_view_seed(track_frames, pairs, min_inliers // 2)
        if poses is None:
            return None, points
    _pnp_loop(track_frames, frames, rays, has, poses, points)
    if len(poses) < 2:
        return None, points
    if two_view:
        poses, points = align_local(frames, poses, points, flight, georef)
        if poses is None:
            return None, points
    for f in track_frames:  # frames PnP could not place: metadata pose at their GNSS fix
        if f not in poses:
            pose = metadata_pose_of(frames[f], frames, flight, georef)
            if pose is not None:
                poses[f] = pose
    pose_list = [poses.get(f) for f in track_frames]
    known = np.array([p is not None for p in pose_list])
    tri = triangulate_tracks(rays, has & known[None, :], pose_list)
    fill = ~np.isfinite(carried[:, 0])
    points = np.where(fill[:, None], tri, carried)
    return poses, points


def align_local(
    frames: dict[int, Frame], poses: dict[int, Pose], points: np.ndarray, flight: FlightState, georef: Georeferencer
) -> tuple[dict[int, Pose] | None, np.ndarray]:
    """Move a two-view reconstruction (unit baseline) into the model frame.

    With GNSS: the similarity that best maps the camera centres onto their
    GNSS positions (mapped into the model frame) while keeping the mean
    optical axis on the gravity prior. Without GNSS: the mean optical axis to
    nadir, the first camera's image top to north, the scale from the flight
    height (or a unit baseline when unknown).
    """
    ids = sorted(poses)
    obs = []
    for f in ids:
        a, s_a = georef.axis_prior_model(frames[f])
        obs.append(GeorefObservation(poses[f].C, georef.gnss_in_model(frames[f]), poses[f].R[2], a, s_a))
    if sum(o.gnss_world is not None for o in obs) >= 2:
        sim, stats = estimate_similarity(obs, georef.sigma_xy, georef.sigma_z)
        if stats.get("status") != "ok" or not np.isfinite(sim.s) or sim.s <= 0:
            return None, points
    else:
        sim = _level_without_gnss(poses, ids, points, flight.flight_height)
    # ``sim`` maps local -> model frame here (GNSS was expressed in the model frame).
    new_poses = {f: sim.apply_pose(p) for f, p in poses.items()}
    new_pts = points.copy()
    fin = np.isfinite(points[:, 0])
    new_pts[fin] = sim.apply(points[fin])
    return new_poses, new_pts


def _level_without_gnss(poses: dict[int, Pose], ids: list[int], points: np.ndarray,
                        flight_height: float | None) -> Similarity:
    """Gravity from the mean optical axis, heading from the first camera, scale from height."""
    axis = np.mean([poses[f].R[2] for f in ids], axis=0)
    axis /= np.linalg.norm(axis)
    top = -poses[ids[0]].R[1]
    # A rotation taking the axis to nadir and the image top (projected) to north.
    z_new = axis
    y_new = top - np.dot(top, z_new) * z_new
    y_new /= np.linalg.norm(y_new)
    x_new = np.cross(z_new, y_new)  # east = down x north
    B = np.vstack([x_new, y_new, z_new])  # rows: model directions of world east, north, down
    Rw = np.diag([1.0, 1.0, -1.0]) @ B  # model -> world (x east, y north, z up): a rotation
    finite = np.isfinite(points[:, 0])
    depth = np.median((points[finite] - poses[ids[0]].C) @ axis) if finite.any() else 1.0
    s = 1.0
    if flight_height and depth > 0:
        s = flight_height / depth
    h = flight_height if flight_height else depth
    t = np.array([0.0, 0.0, h]) - s * Rw @ poses[ids[0]].C
    return Similarity(s=s, R=Rw, t=t)
