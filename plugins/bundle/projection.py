"""Pinhole + Brown projection with analytic Jacobians (shared by the BA solvers).

Pose convention: world-to-camera ``R`` and centre ``C`` (metres), so that
``X_cam = R (X - C)``. Rotation updates are left perturbations in the camera
frame, ``R <- exp([dtheta]x) R``. Intrinsic updates act on a focal *scale*
``s`` (``fx = s fx0``, ``fy = s fy0``), on the principal point ``cx``, ``cy``
(pixels) and on the Brown coefficients ``k1``, ``k2``, ``k3``, ``p1``, ``p2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zedmap_gis.stages import INTRINSIC_NAMES


@dataclass
class Intrinsics:
    """Intrinsics at the observation resolution (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0


def project(
    R: np.ndarray,
    C: np.ndarray,
    X: np.ndarray,
    K: Intrinsics,
    jacobians: bool = False,
    refine: tuple[str, ...] = (),
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """Project points ``X`` (M, 3) with per-observation poses ``R`` (M, 3, 3), ``C`` (M, 3).

    Returns ``(uv (M, 2), depth (M,), jac)``; ``jac`` (when requested) holds
    ``"rot"`` (M, 2, 3), ``"center"`` (M, 2, 3), ``"point"`` (M, 2, 3) and
    ``"intr"`` (M, 2, len(refine)) for the names in ``refine``.
    """
    d = X - C
    Xc = np.einsum("mij,mj->mi", R, d)
    z = Xc[:, 2]
    zi = 1.0 / np.where(np.abs(z) < 1e-9, 1e-9, z)
    x = Xc[:, 0] * zi
    y = Xc[:, 1] * zi
    r2 = x * x + y * y
    rad = 1.0 + r2 * (K.k1 + r2 * (K.k2 + r2 * K.k3))
    xd = x * rad + 2.0 * K.p1 * x * y + K.p2 * (r2 + 2.0 * x * x)
    yd = y * rad + K.p1 * (r2 + 2.0 * y * y) + 2.0 * K.p2 * x * y
    uv = np.column_stack([K.fx * xd + K.cx, K.fy * yd + K.cy])
    if not jacobians:
        return uv, z, None
    drad = K.k1 + r2 * (2.0 * K.k2 + 3.0 * K.k3 * r2)  # d rad / d r2
    dxd_dx = rad + 2.0 * x * x * drad + 2.0 * K.p1 * y + 6.0 * K.p2 * x
    dxd_dy = 2.0 * x * y * drad + 2.0 * K.p1 * x + 2.0 * K.p2 * y
    dyd_dx = 2.0 * x * y * drad + 2.0 * K.p1 * x + 2.0 * K.p2 * y
    dyd_dy = rad + 2.0 * y * y * drad + 6.0 * K.p1 * y + 2.0 * K.p2 * x
    M = len(X)
    # d(u,v)/d(x,y) then d(x,y)/d Xc
    Jd = np.empty((M, 2, 2))
    Jd[:, 0, 0] = K.fx * dxd_dx
    Jd[:, 0, 1] = K.fx * dxd_dy
    Jd[:, 1, 0] = K.fy * dyd_dx
    Jd[:, 1, 1] = K.fy * dyd_dy
    Jp = np.zeros((M, 2, 3))
    Jp[:, 0, 0] = zi
    Jp[:, 0, 2] = -x * zi
    Jp[:, 1, 1] = zi
    Jp[:, 1, 2] = -y * zi
    J_xc = np.einsum("mij,mjk->mik", Jd, Jp)  # (M, 2, 3) d uv / d Xc
    # d Xc / d theta = -[Xc]x
    skew = np.zeros((M, 3, 3))
    skew[:, 0, 1] = -Xc[:, 2]
    skew[:, 0, 2] = Xc[:, 1]
    skew[:, 1, 0] = Xc[:, 2]
    skew[:, 1, 2] = -Xc[:, 0]
    skew[:, 2, 0] = -Xc[:, 1]
    skew[:, 2, 1] = Xc[:, 0]
    j_rot = -np.einsum("mij,mjk->mik", J_xc, skew)
    j_point = np.einsum("mij,mjk->mik", J_xc, R)
    j_center = -j_point
    cols = []
    for name in refine:
        if name == "f":
            cols.append(np.stack([K.fx * xd, K.fy * yd], axis=1))
        elif name == "k1":
            cols.append(np.stack([K.fx * x * r2, K.fy * y * r2], axis=1))
        elif name == "k2":
            cols.append(np.stack([K.fx * x * r2 * r2, K.fy * y * r2 * r2], axis=1))
        elif name == "k3":
            cols.append(np.stack([K.fx * x * r2**3, K.fy * y * r2**3], axis=1))
        elif name == "cx":
            cols.append(np.stack([np.ones(M), np.zeros(M)], axis=1))
        elif name == "cy":
            cols.append(np.stack([np.zeros(M), np.ones(M)], axis=1))
        elif name == "p1":
            cols.append(np.stack([K.fx * 2.0 * x * y, K.fy * (r2 + 2.0 * y * y)], axis=1))
        elif name == "p2":
            cols.append(np.stack([K.fx * (r2 + 2.0 * x * x), K.fy * 2.0 * x * y], axis=1))
        else:
            raise ValueError(f"cannot refine intrinsic {name!r}; choose from {INTRINSIC_NAMES}")
    j_intr = np.stack(cols, axis=2) if cols else np.zeros((M, 2, 0))
    return uv, z, {"rot": j_rot, "center": j_center, "point": j_point, "intr": j_intr}


def small_rotation(theta: np.ndarray) -> np.ndarray:
    """exp([theta]x) for axis-angle vectors (..., 3) (Rodrigues)."""
    theta = np.asarray(theta, dtype=float)
    angle = np.linalg.norm(theta, axis=-1, keepdims=True)
    k = np.where(angle > 1e-12, theta / np.maximum(angle, 1e-12), 0.0)
    K = np.zeros((*theta.shape[:-1], 3, 3))
    K[..., 0, 1] = -k[..., 2]
    K[..., 0, 2] = k[..., 1]
    K[..., 1, 0] = k[..., 2]
    K[..., 1, 2] = -k[..., 0]
    K[..., 2, 0] = -k[..., 1]
    K[..., 2, 1] = k[..., 0]
    a = angle[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)
