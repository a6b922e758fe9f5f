"""One global bundle adjustment over every window's tie-points (``bundle.final_adjustment``).

The windows (paper 3.2) adjust three frames at a time, chained by fixed pose
anchors, and refine the radial distortion of each window on its own few
views. Once the stream has ended, every window's tie-points are adjusted
together: the points that share an observation (the same pixel of the same
frame) are merged, every adjusted frame gets its GNSS prior at full weight
(the windows divide it by ``anchored_prior_factor``) and its attitude prior,
and the intrinsics (``bundle.final_intrinsics``, radial distortion by
default) are shared by the whole flight when they were guessed. With a free
gauge (``zedmap calibrate``), the same adjustment self-calibrates the camera,
principal point and tangential distortion included: a three-frame window
cannot separate the principal point from its tilt, the whole flight can, and
a serpentine one best (opposite headings shift the ground opposite ways). The
focal length is left alone: over flat ground it trades against the height
above ground (docs/tuning.md#bundle).

Units: model-frame metres for poses and points (world-to-camera rotations,
camera centres), full-resolution pixels for observations; the problem itself
is solved at the windows' matching resolution, as the windows are.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model import CameraModel, Pose
from ..stages import BAProblem, BundleAdjuster
from .problem import matching_camera


@dataclass
class WindowTracks:
    """One solved window's tie-points, kept for the final adjustment.

    ``obs_frame`` (M,) stream indices, ``obs_point`` (M,) indices into
    ``points`` (T, 3) model-frame metres, ``obs_uv`` (M, 2) full-resolution
    pixels; ``poses`` the window's poses (model frame) after its BA;
    ``scale`` the (horizontal, vertical) matching resolution over the full
    resolution at which the window was solved.
    """

    obs_frame: np.ndarray
    obs_point: np.ndarray
    obs_uv: np.ndarray
    points: np.ndarray
    poses: dict[int, Pose]
    scale: tuple[float, float] = (1.0, 1.0)


@dataclass
class FinalAdjustment:
    """Outcome of :func:`adjust_globally`: refined poses (model frame) of every adjusted
    frame, the refined full-resolution camera, and JSON-ready statistics."""

    poses: dict[int, Pose]
    camera: CameraModel
    stats: dict[str, Any] = field(default_factory=dict)


def merge_tracks(log: list[WindowTracks]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[int, Pose]]:
    """Merge every window's tie-points into one set.

    Two window points are one point when they share an observation: the same
    pixel of the same frame (to 1e-3 pixel; SIFT gives one keypoint index per
    dominant orientation, so positions, not indices, tell keypoints apart).
    Returns ``(points (N, 3), obs_frame (M,), obs_point (M,), obs_uv (M, 2),
    poses)``: a merged point takes the latest window's estimate, each pixel is
    observed once, and each frame takes the pose of the latest window that
    holds it.
    """
    parent: dict[Any, Any] = {}

    def find(x: Any) -> Any:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:  # path compression
            parent[x], x = root, parent[x]
        return root

    keys: list[list[tuple[int, float, float]]] = []
    for w, tr in enumerate(log):
        k = [(int(f), round(float(u), 3), round(float(v), 3)) for f, (u, v) in zip(tr.obs_frame, tr.obs_uv)]
        keys.append(k)
        for t in range(len(tr.points)):
            parent.setdefault(("p", w, t), ("p", w, t))
        for key, t in zip(k, tr.obs_point):
            parent.setdefault(key, key)
            a, b = find(("p", w, int(t))), find(key)
            if a != b:
                parent[b] = a
    ids: dict[Any, int] = {}
    points: list[np.ndarray] = []
    poses: dict[int, Pose] = {}
    for w, tr in enumerate(log):
        poses.update(tr.poses)
        for t in range(len(tr.points)):
            root = find(("p", w, t))
            if root not in ids:
                ids[root] = len(points)
                points.append(tr.points[t])
            else:
                points[ids[root]] = tr.points[t]
    seen: set[tuple[int, float, float]] = set()
    of: list[int] = []
    op: list[int] = []
    ouv: list[np.ndarray] = []
    for w, tr in enumerate(log):
        for key, t, uv in zip(keys[w], tr.obs_point, tr.obs_uv):
            if key in seen:
                continue
            seen.add(key)
            of.append(key[0])
            op.append(ids[find(("p", w, int(t)))])
            ouv.append(uv)
    return (np.array(points, dtype=float).reshape(-1, 3), np.array(of, dtype=np.int64),
            np.array(op, dtype=np.int64), np.array(ouv, dtype=float).reshape(-1, 2), poses)


def adjust_globally(
    log: list[WindowTracks],
    backend: BundleAdjuster,
    camera: CameraModel,
    priors: dict[int, tuple[np.ndarray, np.ndarray]],
    axis_priors: dict[int, tuple[np.ndarray, float]],
    refine: tuple[str, ...],
    huber_px: float,
    max_iterations: int,
    max_reprojection_px: float,
    fixed: set[int] | None = None,
) -> FinalAdjustment | None:
    """Adjust every window's tie-points and frames together; ``None`` if it does not help.

    ``camera`` is the full-resolution camera. The observations are solved at
    the latest window's matching resolution (``WindowTracks.scale``), as in the
    windows, so ``huber_px`` and ``max_reprojection_px`` keep their meaning.
    ``priors`` / ``axis_priors`` as in :class:`~zedmap_gis.stages.BAProblem`
    (model frame); ``fixed`` frames hold the gauge when there are no GNSS
    priors. Two rounds: the second without observations beyond
    ``max_reprojection_px``. The result is rejected (``None``) when the solver
    does not converge or ends above the windows' own reprojection error.
    """
    t0 = time.perf_counter()
    points, of, op, ouv, poses = merge_tracks(log)
    if len(points) < 10 or len(poses) < 3:
        return None
    sx, sy = (float(v) for v in log[-1].scale)
    cam_m = matching_camera(camera, sx, sy)
    uv_m = np.column_stack([(ouv[:, 0] + 0.5) * sx - 0.5, (ouv[:, 1] + 0.5) * sy - 0.5])
    problem = BAProblem(
        camera=cam_m, poses=dict(poses), fixed=set(fixed or ()), priors={f: p for f, p in priors.items() if f in poses},
        points=points.copy(), obs_frame=of, obs_point=op, obs_uv=uv_m, huber_px=huber_px,
        max_iterations=max_iterations, refine_intrinsics=tuple(refine),
        axis_priors={f: a for f, a in axis_priors.items() if f in poses},
    )
    sol = backend.solve(problem)
    rmse_initial = sol.rmse_initial
    iterations = sol.iterations
    e = np.linalg.norm(sol.residuals, axis=1)
    keep = e <= max_reprojection_px
    counts = np.bincount(op[keep], minlength=len(points))
    keep &= counts[op] >= 2
    removed = int((~keep).sum())
    if removed:
        used = np.unique(op[keep])
        remap = np.full(len(points), -1)
        remap[used] = np.arange(len(used))
        problem = dataclasses.replace(
            problem, camera=sol.camera, poses=sol.poses, points=sol.points[used],
            obs_frame=of[keep], obs_point=remap[op[keep]], obs_uv=problem.obs_uv[keep],
        )
        sol = backend.solve(problem)
        iterations += sol.iterations
    stats: dict[str, Any] = {
        "frames": len(poses), "points": len(problem.points), "observations": len(problem.obs_frame),
        "removed_observations": removed, "rmse_initial_px": float(rmse_initial),
        "rmse_final_px": float(sol.rmse_final), "iterations": int(iterations),
        "refined": list(refine), "converged": bool(sol.converged),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    if not sol.converged or not np.isfinite(sol.rmse_final) or sol.rmse_final > rmse_initial:
        return None
    full = dataclasses.replace(
        camera, fx=sol.camera.fx / sx, fy=sol.camera.fy / sy, cx=(sol.camera.cx + 0.5) / sx - 0.5,
        cy=(sol.camera.cy + 0.5) / sy - 0.5, k1=sol.camera.k1, k2=sol.camera.k2, k3=sol.camera.k3,
        p1=sol.camera.p1, p2=sol.camera.p2,
    )
    shift = [float(np.linalg.norm(sol.poses[f].C - poses[f].C)) for f in poses]
    stats.update(k1=float(full.k1), k2=float(full.k2), k3=float(full.k3), p1=float(full.p1), p2=float(full.p2),
                 cx=float(full.cx), cy=float(full.cy), max_centre_shift=max(shift),
                 median_centre_shift=float(np.median(shift)))
    return FinalAdjustment(poses=dict(sol.poses), camera=full, stats=stats)


def moved_with(pose: Pose, ref_old: Pose, ref_new: Pose) -> Pose:
    """``pose`` moved rigidly as its reference frame moved from ``ref_old`` to ``ref_new``.

    Poses are world-to-camera rotations and camera centres (model frame): the
    world-to-world motion ``D`` with ``D(ref_old) = ref_new`` is applied to
    ``pose`` (for a cluster member posed by PnP relative to its window).
    """
    dR = ref_new.R.T @ ref_old.R  # camera-to-world of new, after world-to-camera of old
    C = dR @ (pose.C - ref_old.C) + ref_new.C
    R = pose.R @ dR.T
    return Pose(R=R, C=C)


def with_intrinsics(camera: CameraModel, refined: CameraModel) -> CameraModel:
    """``camera`` (any resolution) with the focal length, principal point and distortion
    of ``refined`` (any resolution of the same sensor), resized by
    :meth:`CameraModel.scaled_to_width`; ``camera`` keeps its size and provenance."""
    return dataclasses.replace(refined.scaled_to_width(camera.width), width=camera.width, height=camera.height,
                               source=camera.source, guessed=camera.guessed)
