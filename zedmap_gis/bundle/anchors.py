"""Sparse metric anchors: the BA tie-points as z-depth in the middle frame (paper 3.1).

Each anchor carries a one-sigma depth uncertainty from its triangulation
geometry: for a point at depth ``z`` seen under a largest ray angle ``alpha``
with reprojection error ``e`` pixels (its own RMS, at least the window's),
``sigma_z ~ z * e / (f * alpha) / sqrt(n_obs - 1)`` (metres).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_path
from ..model import Anchors, CameraModel, Pose
from ..stages import BASolution
from .triangulate import max_ray_angle


def make_anchors(
    frame: int,
    pose: Pose,
    camera: CameraModel,
    points: np.ndarray,
    point_rms_px: np.ndarray,
    n_obs: np.ndarray,
    angle_deg: np.ndarray,
    window_rms_px: float,
    pixel_scale: float,
) -> Anchors:
    """Anchors of ``frame`` from world ``points`` (N, 3) that it observes.

    ``camera`` is the frame's full-resolution camera; residuals are in pixels
    at the matching resolution, ``pixel_scale`` = full-resolution pixels per
    matching pixel. Points behind the camera or outside the image are dropped.
    """
    Xc = (points - pose.C) @ pose.R.T
    z = Xc[:, 2]
    front = z > 0
    uv = np.full((len(points), 2), np.nan)
    if front.any():
        uv[front] = camera.project(Xc[front])
    inside = (
        front
        & (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5)
        & (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height - 0.5)
    )
    e_px = np.maximum(point_rms_px, window_rms_px) * pixel_scale  # full-res pixels
    alpha = np.radians(np.maximum(angle_deg, 1e-3))
    sigma = z * e_px / (camera.fx * alpha) / np.sqrt(np.maximum(n_obs - 1, 1))
    keep = inside & np.isfinite(sigma)
    return Anchors(
        frame=frame,
        uv=uv[keep],
        depth=z[keep].astype(np.float64),
        sigma=sigma[keep].astype(np.float64),
        points=points[keep],
    )


@dataclass
class SolvedPoints:
    """A solved window's tie-points with what makes them trustworthy as depth anchors.

    ``point_rms`` (N,) reprojection RMS (pixels at the matching resolution),
    ``n_obs`` (N,) views, ``angle`` (N,) largest ray angle (degrees), ``observed``
    (N, F) which of the window's ``track_frames`` see each point, ``reliable`` (N,)
    within the reprojection limit and triangulated under a large enough angle.
    """

    points: np.ndarray
    point_rms: np.ndarray
    n_obs: np.ndarray
    angle: np.ndarray
    observed: np.ndarray
    reliable: np.ndarray
    track_frames: list[int]
    camera: CameraModel
    rmse_px: float
    pixel_scale: float

    @classmethod
    def from_solution(cls, sol: BASolution, obs_point: np.ndarray, obs_frame: np.ndarray, track_frames: list[int],
                      camera: CameraModel, pixel_scale: float, max_reprojection_px: float,
                      min_triangulation_deg: float) -> SolvedPoints:
        """``camera``: the full-resolution camera; ``pixel_scale`` full-resolution pixels per
        matching pixel; the limits from ``bundle.max_reprojection_px`` and
        ``bundle.min_triangulation_deg``."""
        track_frames = [f for f in track_frames if f in sol.poses]  # frames no initialisation could place
        e = np.linalg.norm(sol.residuals, axis=1)
        n = len(sol.points)
        n_obs = np.bincount(obs_point, minlength=n)
        sq = np.bincount(obs_point, weights=e * e, minlength=n)
        point_rms = np.sqrt(sq / np.maximum(n_obs, 1))
        max_e = np.zeros(n)
        np.maximum.at(max_e, obs_point, e)
        cent = np.array([sol.poses[f].C for f in track_frames])
        observed = np.zeros((n, len(track_frames)), bool)
        observed[obs_point, [track_frames.index(f) for f in obs_frame]] = True
        ang = max_ray_angle(sol.points, observed, cent)
        reliable = (max_e <= max_reprojection_px) & (ang >= min_triangulation_deg)
        return cls(sol.points, point_rms, n_obs, ang, observed, reliable, track_frames, camera,
                   float(sol.rmse_final), pixel_scale)

    def seen_by(self, frame: int) -> np.ndarray:
        """(N,) which reliable points ``frame`` observes (all reliable ones for a frame
        outside the window)."""
        if frame in self.track_frames:
            return self.reliable & self.observed[:, self.track_frames.index(frame)]
        return self.reliable

    def anchors(self, frame: int, pose: Pose, select: np.ndarray | None = None) -> Anchors:
        """The anchors of ``frame`` at ``pose`` from the points ``select`` (default: the
        reliable points)."""
        sel = self.reliable if select is None else select
        return make_anchors(frame, pose, self.camera, self.points[sel], self.point_rms[sel], self.n_obs[sel],
                            self.angle[sel], self.rmse_px, self.pixel_scale)


def save_anchors(path: Path, anchors: Anchors, camera: CameraModel, pose: Pose) -> None:
    """Write anchors (+ the camera and pose they refer to) as ``.npz`` for inspection."""
    with atomic_path(path) as tmp:
        np.savez_compressed(
            tmp,
            frame=anchors.frame,
            uv=anchors.uv,
            depth=anchors.depth,
            sigma=anchors.sigma,
            points=anchors.points,
            K=camera.K,
            dist=camera.dist,
            size=np.array([camera.width, camera.height]),
            R=pose.R,
            C=pose.C,
        )


def coverage_quadrants(anchors: Anchors, width: int, height: int) -> list[int]:
    """Anchor counts in the four image quadrants (TL, TR, BL, BR)."""
    u, v = anchors.uv[:, 0], anchors.uv[:, 1]
    left, top = u < width / 2, v < height / 2
    return [int((left & top).sum()), int((~left & top).sum()),
            int((left & ~top).sum()), int((~left & ~top).sum())]
