"""A window's bundle-adjustment problem: observations, initial points, priors, the robust solve.

Observations are at the matching resolution (the pixels the features were
found on, ``u_match = (u_full + 0.5) * s - 0.5``); poses and points in the
model frame (metres, world-to-camera rotations).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import BundleConfig
from ..georef import Georeferencer
from ..matching import FeatureStore
from ..model import CameraModel, Frame, Pose
from ..stages import BAProblem, BASolution, BundleAdjuster
from .triangulate import max_ray_angle


@dataclass
class WindowTracks2D:
    """The tracks of one window: ``kp_idx`` (T, F) keypoint index per track and frame of
    ``track_frames`` (-1 = not seen), ``uv`` (T, F, 2) full-resolution pixels, ``rays``
    (T, F, 2) normalised image coordinates, ``feats`` each frame's features, ``scale``
    the matching resolution over the full one (horizontal, vertical)."""

    track_frames: list[int]
    kp_idx: np.ndarray
    uv: np.ndarray
    rays: np.ndarray
    feats: dict[int, Any]
    scale: tuple[float, float]

    @property
    def has(self) -> np.ndarray:
        return self.kp_idx >= 0


def window_tracks(tracks: Any, store: FeatureStore, frames: dict[int, Frame], camera: CameraModel) -> WindowTracks2D:
    """Pixels and rays of the matched tracks of a window (``matching.match_window``'s tracks)."""
    track_frames = list(tracks.frames)
    kp_idx = np.asarray(tracks.index)
    feats = {f: store.get(frames[f]) for f in track_frames}
    T, F = kp_idx.shape
    uv = np.full((T, F, 2), np.nan)
    for j, f in enumerate(track_frames):
        m = kp_idx[:, j] >= 0
        uv[m, j] = feats[f].keypoints[kp_idx[m, j]]
    has = kp_idx >= 0
    rays = np.full((T, F, 2), np.nan)
    for j in range(F):
        m = has[:, j]
        if m.any():
            rays[m, j] = camera.pixel_rays(uv[m, j])[:, :2]
    return WindowTracks2D(track_frames, kp_idx, uv, rays, feats, store.scales_of(track_frames[0]))


def matching_camera(camera: CameraModel, sx: float, sy: float) -> CameraModel:
    """``camera`` (full resolution) at the matching resolution (scales ``sx``, ``sy``)."""
    return dataclasses.replace(
        camera,
        width=int(round(camera.width * sx)),
        height=int(round(camera.height * sy)),
        fx=camera.fx * sx,
        fy=camera.fy * sy,
        cx=(camera.cx + 0.5) * sx - 0.5,
        cy=(camera.cy + 0.5) * sy - 0.5,
    )


def refined_intrinsics(mode: str, camera: CameraModel, anchored: bool) -> tuple[str, ...]:
    """The intrinsics a window refines (``bundle.refine_intrinsics``). The focal length is
    only well determined once pose anchors fix the scale."""
    if mode == "none" or (mode == "auto" and not camera.guessed):
        return ()
    if mode == "radial" or not anchored:
        return ("k1", "k2")
    return ("f", "k1", "k2")


@dataclass
class WindowProblem:
    """A window's BA problem and, for its points, ``pts_idx`` (the track of each point)."""

    problem: BAProblem
    pts_idx: np.ndarray


def build_problem(
    t2d: WindowTracks2D,
    poses: dict[int, Pose],
    points: np.ndarray,
    carried: np.ndarray,
    anchors: list[int],
    frames: dict[int, Frame],
    georef: Georeferencer,
    bundle: BundleConfig,
    camera: CameraModel,
    refine: tuple[str, ...],
    holding: bool,
) -> WindowProblem | str:
    """The BA problem of a window at the matching resolution (``camera`` scaled to it), or
    the reason there is none.

    Points seen in two posed frames, in front of them, under a large enough ray
    angle (carried points always) are adjusted. Fixed: the anchor frames (else
    the first frame when there are no GNSS priors); GNSS priors on the others
    (widened by ``anchored_prior_factor`` in anchored windows), gravity priors
    when nothing is fixed. Carried points stay fixed with fewer than two fixed
    frames (the scale would be free) and while the focal length is refined
    (``holding``); otherwise they are re-adjusted with the new views.
    """
    track_frames, has = t2d.track_frames, t2d.has
    sx, sy = t2d.scale
    fixed = set(anchors)
    fixed_pts = np.isfinite(carried[:, 0])
    valid_pt = np.isfinite(points[:, 0])
    pose_list = [poses.get(f) for f in track_frames]
    centers = np.array([p.C if p is not None else [np.nan] * 3 for p in pose_list])
    obs_mask = has & np.array([p is not None for p in pose_list])[None, :] & valid_pt[:, None]
    angles = max_ray_angle(np.nan_to_num(points), obs_mask, np.nan_to_num(centers))
    good = valid_pt & (obs_mask.sum(1) >= 2) & ((angles >= 0.5 * bundle.min_triangulation_deg) | fixed_pts)
    for j, f in enumerate(track_frames):  # cheirality at initialisation
        p = poses.get(f)
        if p is None:
            continue
        z = ((points - p.C) @ p.R.T)[:, 2]
        good &= ~(obs_mask[:, j] & ~(z > 0))
    pts_idx = np.nonzero(good)[0]
    if len(pts_idx) < bundle.min_inliers:
        return f"only {len(pts_idx)} points triangulated"
    o_t, o_j = np.nonzero(obs_mask[pts_idx])
    uv_m = t2d.uv[pts_idx[o_t], o_j]
    obs_uv = np.column_stack([(uv_m[:, 0] + 0.5) * sx - 0.5, (uv_m[:, 1] + 0.5) * sy - 0.5])

    priors: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    factor = bundle.anchored_prior_factor if fixed else 1.0
    for f in track_frames:
        if f in fixed or f not in poses or factor <= 0:
            continue
        g = georef.gnss_in_model(frames[f])
        if g is not None:
            sig = np.array([bundle.gnss_sigma_xy] * 2 + [bundle.gnss_sigma_z]) * factor / georef.similarity.s
            priors[f] = (g, sig)
    axis_priors: dict[int, tuple[np.ndarray, float]] = {}
    if not fixed:
        for f in track_frames:
            if f in poses:
                axis_priors[f] = georef.axis_prior_model(frames[f])
    if not fixed and not priors:
        fixed = {track_frames[0]}  # no GNSS: fix the gauge on the first camera
    hold_pts = fixed_pts & ((len(fixed) < 2) | holding)
    problem = BAProblem(
        camera=matching_camera(camera, sx, sy),
        poses={f: poses[f] for f in track_frames if f in poses},
        fixed=fixed,
        priors=priors,
        points=points[pts_idx].copy(),
        obs_frame=np.array([track_frames[j] for j in o_j]),
        obs_point=o_t,
        obs_uv=obs_uv,
        huber_px=bundle.huber_px,
        max_iterations=bundle.max_iterations,
        refine_intrinsics=refine,
        fixed_points=hold_pts[pts_idx],
        axis_priors=axis_priors,
    )
    return WindowProblem(problem=problem, pts_idx=pts_idx)


@dataclass
class RobustSolution:
    """The solution of a window after the outlier round: ``problem`` as last solved,
    ``pts_idx`` the track of each remaining point, ``removed`` outlier observations."""

    solution: BASolution
    problem: BAProblem
    pts_idx: np.ndarray
    removed: int
    iterations: int
    rmse_initial: float


def solve_robust(backend: BundleAdjuster, wp: WindowProblem, max_reprojection_px: float) -> RobustSolution:
    """Solve, drop observations off by more than ``max_reprojection_px`` (and points left
    with fewer than two, unless fixed), solve again from the first solution."""
    problem, pts_idx = wp.problem, wp.pts_idx
    sol = backend.solve(problem)
    rmse_initial, iters = sol.rmse_initial, sol.iterations
    obs_point = problem.obs_point
    keep_obs = np.linalg.norm(sol.residuals, axis=1) <= max_reprojection_px
    counts = np.bincount(obs_point[keep_obs], minlength=len(pts_idx))
    keep_pt = (counts >= 2) | problem.fixed_points
    keep_obs &= keep_pt[obs_point]
    removed = int((~keep_obs).sum())
    if removed:
        new_id = np.full(len(pts_idx), -1)
        new_id[keep_pt] = np.arange(int(keep_pt.sum()))
        problem = dataclasses.replace(
            problem,
            camera=sol.camera,
            poses=sol.poses,
            points=sol.points[keep_pt],
            obs_frame=problem.obs_frame[keep_obs],
            obs_point=new_id[obs_point[keep_obs]],
            obs_uv=problem.obs_uv[keep_obs],
            fixed_points=problem.fixed_points[keep_pt],
        )
        pts_idx = pts_idx[keep_pt]
        sol = backend.solve(problem)
        iters += sol.iterations
    return RobustSolution(sol, problem, pts_idx, removed, int(iters), float(rmse_initial))
