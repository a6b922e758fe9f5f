"""Georeferencing: the similarity from the reconstruction frame to the project frame.

Bundle adjustment chains windows through fixed pose anchors, so the
reconstruction ("model frame") is internally consistent, and the first
window's GNSS priors put it close to the project frame. Its global scale,
rotation and offset are then best fixed from *all* GNSS fixes together (the
noise of one fix averages out over the flight), plus the cameras' gravity
direction (gimbal or nadir attitude), which pins the tilt that GNSS alone
cannot resolve along a single strip. Ground control points (surveyed markers
triangulated in the model frame, :mod:`zedmap_gis.georef.control`) join as point
correspondences with their own, much smaller, sigmas.

``world = s R model + t`` with world = project CRS minus the local origin (metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..model import Pose


@dataclass(frozen=True)
class Similarity:
    """``x_world = s R x_model + t`` (metres)."""

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def apply(self, X: np.ndarray) -> np.ndarray:
        return self.s * np.asarray(X, dtype=float) @ self.R.T + self.t

    def inverse_apply(self, Y: np.ndarray) -> np.ndarray:
        return (np.asarray(Y, dtype=float) - self.t) @ self.R / self.s

    def apply_pose(self, pose: Pose) -> Pose:
        """Pose in the target frame: ``R' = R R_s^T``, ``C' = s R_s C + t``."""
        return Pose(R=pose.R @ self.R.T, C=self.apply(pose.C[None])[0])

    def is_identity(self) -> bool:
        return abs(self.s - 1.0) < 1e-12 and np.allclose(self.R, np.eye(3)) and np.allclose(self.t, 0)

    def to_dict(self) -> dict:
        return {"scale": self.s, "R": self.R.tolist(), "translation": self.t.tolist(),
                "rotation_deg": float(np.degrees(Rotation.from_matrix(self.R).magnitude()))}


@dataclass
class GeorefObservation:
    """One frame's link between the model and the project frame."""

    center_model: np.ndarray
    gnss_world: np.ndarray | None
    axis_model: np.ndarray
    axis_prior: np.ndarray | None
    axis_sigma: float


@dataclass
class ControlObservation:
    """A ground control point: ``model`` its position triangulated in the model frame,
    ``world`` its surveyed position in the project frame (CRS minus the local origin),
    both metres; ``sigma_xy`` / ``sigma_z`` one-sigma trust (metres, project frame)."""

    name: str
    model: np.ndarray
    world: np.ndarray
    sigma_xy: float
    sigma_z: float


def estimate_similarity(
    obs: list[GeorefObservation],
    sigma_xy: float,
    sigma_z: float,
    robust_k: float = 3.0,
    control: list[ControlObservation] | None = None,
    control_k: float = 4.0,
) -> tuple[Similarity, dict]:
    """Weighted similarity from camera centres (GNSS), optical axes (gravity priors)
    and ground control points.

    Minimises ``sum |(s R c_i + t - g_i) / sigma|^2 + sum |(R a_i - a0_i) / sigma_a|^2
    + sum |(s R m_j + t - w_j) / sigma_j|^2`` with GNSS outliers (beyond ``robust_k``
    sigmas) removed iteratively, and control points beyond ``control_k`` sigmas
    (the norm of the residual vector in sigmas) rejected one at a time, the worst
    first, while at least three remain. With three or more control points a constant
    offset of the GNSS fixes is estimated too (``control["gnss_offset_m"]``, metres: GNSS
    minus the control points' frame), and the GNSS statistics are after removing it.
    Three or more control points suffice without GNSS. Returns the similarity and
    statistics (residuals in metres, count used; with control, ``control`` lists
    each point's residual and whether it was used).
    """
    control = list(control or [])
    with_gnss = [o for o in obs if o.gnss_world is not None]
    if len(with_gnss) < 2 and len(control) < 3:
        return Similarity(), {"frames": len(with_gnss), "status": "too few GNSS fixes"}
    C = np.array([o.center_model for o in with_gnss], dtype=float).reshape(-1, 3)
    G = np.array([o.gnss_world for o in with_gnss], dtype=float).reshape(-1, 3)
    axes = [(o.axis_model, o.axis_prior, o.axis_sigma) for o in obs if o.axis_prior is not None]
    M = np.array([c.model for c in control], dtype=float).reshape(-1, 3)
    W = np.array([c.world for c in control], dtype=float).reshape(-1, 3)
    sig_c = np.array([[c.sigma_xy, c.sigma_xy, c.sigma_z] for c in control], dtype=float).reshape(-1, 3)
    use_c = np.ones(len(control), bool)
    # Initial guess: weighted Wahba on centred positions and optical axes, then scale, shift
    # (from the control points alone when there are three or more: they are the best known).
    P, Q = (M, W) if len(control) >= 3 else (C, G)
    a, b = P - P.mean(0), Q - Q.mean(0)
    span = float(np.sqrt((b**2).sum(1).mean())) or 1.0
    H = a.T @ b
    for ax, ax0, _ in axes:
        H += span * np.outer(ax, ax0)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R0 = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    den = float((a**2).sum())
    s0 = float(np.sum((a @ R0.T) * b) / den) if den > 1e-12 else 1.0
    if not np.isfinite(s0) or s0 <= 0:
        s0 = 1.0
    t0 = Q.mean(0) - s0 * R0 @ P.mean(0)
    sig = np.array([sigma_xy, sigma_xy, sigma_z])
    use = np.ones(len(C), bool)
    # With three or more control points the GNSS fixes may share a constant offset (another
    # vertical datum, a barometric altitude): it is estimated (x[7:10]) instead of pulling the fit.
    with_offset = len(control) >= 3 and len(C) > 0

    def gnss_residuals(x: np.ndarray, R: np.ndarray, s: float, rows: np.ndarray | slice) -> np.ndarray:
        off = x[7:10] if with_offset else 0.0
        return (s * C[rows] @ R.T + x[4:7] - G[rows] + off) / sig

    def fun(x: np.ndarray) -> np.ndarray:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        s = np.exp(x[3])
        t = x[4:7]
        r = [gnss_residuals(x, R, s, use).ravel()]
        for a, a0, sa in axes:
            r.append((R @ a - a0) / sa)
        if use_c.any():
            r.append(((s * M[use_c] @ R.T + t - W[use_c]) / sig_c[use_c]).ravel())
        return np.concatenate(r)

    def solve(x: np.ndarray) -> np.ndarray:
        n_res = use.sum() * 3 + 3 * len(axes) + use_c.sum() * 3
        return least_squares(fun, x, method="lm" if n_res >= len(x) else "trf").x

    x = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), [np.log(s0)], t0])
    if with_offset:
        x = np.concatenate([x, np.mean(G - (s0 * C @ R0.T + t0), axis=0)])
    for _ in range(3):
        x = solve(x)
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        s = float(np.exp(x[3]))
        res = gnss_residuals(x, R, s, slice(None))
        norm = np.linalg.norm(res, axis=1) / np.sqrt(3)
        new_use = norm < robust_k
        if not len(C) or new_use.sum() < max(2, len(C) // 2) or np.array_equal(new_use, use):
            break
        use = new_use
    while use_c.sum() > 3:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        s = float(np.exp(x[3]))
        norm_c = np.linalg.norm((s * M @ R.T + x[4:7] - W) / sig_c, axis=1)
        worst = int(np.argmax(np.where(use_c, norm_c, -np.inf)))
        if norm_c[worst] <= control_k:
            break
        use_c[worst] = False
        x = solve(x)
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    s = float(np.exp(x[3]))
    sim = Similarity(s=s, R=R, t=x[4:7].copy())
    resid = gnss_residuals(x, R, s, slice(None)) * sig
    stats = {
        "frames": len(C),
        "used": int(use.sum()),
        "rmse_xy_m": float(np.sqrt(np.mean((resid[use, :2] ** 2).sum(1)))) if use.any() else None,
        "rmse_z_m": float(np.sqrt(np.mean(resid[use, 2] ** 2))) if use.any() else None,
        "axis_priors": len(axes),
        "status": "ok",
        **sim.to_dict(),
    }
    if control:
        rc = sim.apply(M) - W
        stats["control"] = {
            "gnss_offset_m": x[7:10].tolist() if with_offset else None,
            "points": len(control),
            "used": int(use_c.sum()),
            "rmse_xy_m": float(np.sqrt(np.mean((rc[use_c, :2] ** 2).sum(1)))) if use_c.any() else None,
            "rmse_z_m": float(np.sqrt(np.mean(rc[use_c, 2] ** 2))) if use_c.any() else None,
            "residuals": {c.name: {"dx": float(r[0]), "dy": float(r[1]), "dz": float(r[2]), "used": bool(u)}
                          for c, r, u in zip(control, rc, use_c)},
        }
    return sim, stats
