"""Markers triangulated from posed frames: a point from two or more views (DLT + Gauss-Newton).

Used by ground control (markers in the model frame, :mod:`zedmap_gis.georef.control`)
and by the marker check of paper Eq. 4 (:mod:`zedmap_gis.metrics.markers`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..frames.gcp_list import GcpList, GcpObservation
from ..model import CameraModel, Pose


@dataclass
class PosedFrame:
    """A frame with its final pose in CRS metres and its full-resolution camera."""

    name: str
    pose: Pose
    camera: CameraModel
    index: int = -1


@dataclass
class PoseSet:
    """Final poses of a run (``OUT/poses.json``): CRS, frames by file name, and the
    markers the run's georeference was fitted to (``control``, ground control points)."""

    crs: str | None
    frames: dict[str, PosedFrame]
    georeferenced: bool = True
    path: Path | None = None
    control: list[str] = field(default_factory=list)

    def find(self, image: str) -> PosedFrame | None:
        """The frame of an image name (exact, then base name, then case-insensitive)."""
        if image in self.frames:
            return self.frames[image]
        base = Path(image.replace("\\", "/")).name
        if base in self.frames:
            return self.frames[base]
        low = base.lower()
        for k, v in self.frames.items():
            if k.lower() == low:
                return v
        return None


def triangulate(
    rays: np.ndarray, poses: list[Pose], iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """A point from two or more views.

    ``rays`` (M, 2) undistorted normalised image coordinates (x/z, y/z) of
    the observations, ``poses`` the M camera poses (world-to-camera ``R``,
    centre ``C``, metres). Linear (DLT) solution in coordinates centred on the
    cameras, refined by Gauss-Newton on the normalised reprojection error.
    Returns (X (3,), residuals (M, 2) normalised).
    """
    M = len(poses)
    if M < 2:
        raise ValueError("triangulation needs at least two views")
    centre = np.mean([p.C for p in poses], axis=0)
    A = np.zeros((2 * M, 4))
    for k, (xy, p) in enumerate(zip(rays, poses)):
        P = np.hstack([p.R, (-p.R @ (p.C - centre))[:, None]])
        A[2 * k] = xy[0] * P[2] - P[0]
        A[2 * k + 1] = xy[1] * P[2] - P[1]
    _, _, Vt = np.linalg.svd(A)
    h = Vt[-1]
    if abs(h[3]) < 1e-12:
        X = centre + h[:3] * 1e6
    else:
        X = centre + h[:3] / h[3]

    def residual(Xw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.zeros(2 * M)
        J = np.zeros((2 * M, 3))
        for k, (xy, p) in enumerate(zip(rays, poses)):
            q = p.R @ (Xw - p.C)
            z = q[2]
            u, v = q[0] / z, q[1] / z
            r[2 * k], r[2 * k + 1] = u - xy[0], v - xy[1]
            J[2 * k] = (p.R[0] - u * p.R[2]) / z
            J[2 * k + 1] = (p.R[1] - v * p.R[2]) / z
        return r, J

    r, J = residual(X)
    cost = float(r @ r)
    for _ in range(iterations):
        try:
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        Xn = X + step
        rn, Jn = residual(Xn)
        cn = float(rn @ rn)
        if not math.isfinite(cn) or cn > cost:
            break
        X, r, J, cost = Xn, rn, Jn, cn
        if np.linalg.norm(step) < 1e-10 * (1.0 + np.linalg.norm(X - centre)):
            break
    return X, r.reshape(M, 2)


def triangulate_markers(gcp: GcpList, poses: PoseSet) -> dict[str, dict[str, Any]]:
    """Every marker of ``gcp`` triangulated with the final ``poses`` (CRS metres).

    An observation outside its image (full-resolution pixels, e.g. clicked on a
    resized copy) is not used; it is listed in ``outside_image`` (image, GCP-list
    line, pixel).

    Returns per marker: ``status`` (``"measured"`` or ``"unmeasured"`` with a
    ``reason``), ``n_views`` (posed observations), ``n_observations`` (all),
    ``estimate`` and ``reference`` (x, y, z in the poses' CRS), ``error``
    (estimate - reference, metres), ``reprojection_px`` (RMS, full-resolution
    pixels) and ``max_angle_deg`` (largest angle between two rays).
    """
    ref = gcp.to_crs(poses.crs)
    by_marker: dict[str, list[GcpObservation]] = {}
    for o in gcp.observations:
        by_marker.setdefault(o.name, []).append(o)
    out: dict[str, dict[str, Any]] = {}
    for name in gcp.markers:
        obs = by_marker.get(name, [])
        views: list[tuple[PosedFrame, np.ndarray]] = []
        used: set[str] = set()
        outside = []
        for o in obs:
            pf = poses.find(o.image)
            if pf is None or pf.name in used:
                continue
            w, h = pf.camera.width, pf.camera.height
            if not (-0.5 <= o.uv[0] <= w - 0.5 and -0.5 <= o.uv[1] <= h - 0.5):
                outside.append({"image": pf.name, "line": o.line, "pixel": o.uv.tolist()})
                continue
            used.add(pf.name)
            views.append((pf, o.uv))
        rec: dict[str, Any] = {"n_observations": len(obs), "n_views": len(views),
                               "reference": ref[name].tolist()}
        if outside:
            rec["outside_image"] = outside
        if len(views) < 2:
            rec.update(status="unmeasured",
                       reason=f"seen in {len(views)} posed frame(s), triangulation needs 2")
            out[name] = rec
            continue
        rays = np.array([pf.camera.pixel_rays(uv[None])[0, :2] for pf, uv in views])
        pose_list = [pf.pose for pf, _ in views]
        X, res = triangulate(rays, pose_list)
        depths = [float((p.R @ (X - p.C))[2]) for p in pose_list]
        if min(depths) <= 0 or not np.all(np.isfinite(X)):
            rec.update(status="unmeasured", reason="triangulated behind a camera (inconsistent observations)")
            out[name] = rec
            continue
        f = np.array([[pf.camera.fx, pf.camera.fy] for pf, _ in views])
        rp = float(np.sqrt(np.mean(np.sum((res * f) ** 2, axis=1))))
        rays_w = np.array([X - p.C for p in pose_list])
        rays_w /= np.linalg.norm(rays_w, axis=1, keepdims=True)
        cosmin = float(np.clip(np.min(rays_w @ rays_w.T), -1.0, 1.0))
        rec.update(status="measured", estimate=X.tolist(), error=(X - ref[name]).tolist(),
                   reprojection_px=rp, max_angle_deg=math.degrees(math.acos(cosmin)),
                   images=[pf.name for pf, _ in views])
        out[name] = rec
    return out
