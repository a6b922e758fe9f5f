"""``scipy`` bundle adjuster (built-in default).

Two solvers behind one interface, chosen by ``method``:

* ``"schur"`` (default): sparse Levenberg-Marquardt with a Schur complement on
  the points and analytic Jacobians (:mod:`.schur_lm`).
* ``"trf"``: SciPy's ``least_squares`` (trust-region reflective) with a
  ``jac_sparsity`` pattern, finite-difference Jacobian and a Huber loss; kept
  as an independent cross-check (slower: see benchmarks/).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.model import Pose
from zedmap_gis.stages import BAProblem, BASolution, BundleParams, Implementation


@dataclass
class ScipyBundleParams(BundleParams):
    """``method``: ``"schur"`` (own sparse LM, analytic Jacobians) or ``"trf"``
    (scipy.optimize.least_squares with jac_sparsity)."""

    method: str = "schur"


def solve_trf(problem: BAProblem) -> BASolution:
    """Solve with scipy.optimize.least_squares (TRF, sparse finite-difference Jacobian).

    Minimises exactly the ``schur`` objective: Huber on each observation's 2D
    residual norm (threshold ``huber_px`` pixels) plus the quadratic
    camera-centre and optical-axis priors. ``least_squares``' own robust
    losses act on each residual component separately, so the Huber is put in
    the residuals instead: an observation's residual ``r`` (pixels) is scaled
    by ``sqrt(rho(|r|)) / |r|``, whose squared norm is ``rho(|r|)`` (``rho`` =
    ``e^2`` below the threshold, ``2 delta e - delta^2`` above; continuously
    differentiable), and the loss is linear. Priors enter as
    ``(C - C0) / sigma`` and ``(R^T e_z - a0) / sigma``.

    Parameters: per free camera a left rotation increment (radians) and a
    centre increment (metres), the shared intrinsics as in ``schur`` (relative
    focal change, k1, k2), per free point an increment (metres). The Jacobian
    is estimated by finite differences on the ``jac_sparsity`` pattern, the
    trust-region subproblems by LSMR (tight tolerances: the default ones stop
    the subproblem early and leave TRF creeping along the weakly determined
    GNSS gauge), with ``x_scale="jac"``. It stops when the cost decreases by
    less than 1e-5 (relative) in a step, or after ``2 * max_iterations``
    function evaluations (``iterations`` reports the evaluations, not counting
    those of the finite-difference Jacobian).
    """
    import dataclasses

    import scipy.sparse as sp
    from scipy.optimize import least_squares

    from .projection import project, small_rotation
    from .schur_lm import _with_update, huber_cost, intrinsics_of

    t0 = time.perf_counter()
    frames = sorted(problem.poses)
    fidx = {f: i for i, f in enumerate(frames)}
    free = [f for f in frames if f not in problem.fixed]
    slot = {f: k for k, f in enumerate(free)}
    names = tuple(problem.refine_intrinsics)
    nk = len(names)
    N = len(problem.points)
    fixed_pts = np.zeros(N, bool) if problem.fixed_points is None else np.asarray(problem.fixed_points, bool)
    free_pts = np.nonzero(~fixed_pts)[0]
    pslot = np.full(N, -1)
    pslot[free_pts] = np.arange(len(free_pts))
    obs_f = np.array([fidx[f] for f in problem.obs_frame], dtype=int)
    obs_p = np.asarray(problem.obs_point, dtype=int)
    uv_obs = np.asarray(problem.obs_uv, dtype=float)
    M = len(obs_p)
    R0 = np.stack([problem.poses[f].R for f in frames]).astype(float)
    C0 = np.stack([problem.poses[f].C for f in frames]).astype(float)
    K0 = intrinsics_of(problem.camera)
    delta = float(problem.huber_px)
    priors = [(f, np.asarray(c, float), np.asarray(s, float)) for f, (c, s) in problem.priors.items() if f in slot]
    axes = [(f, np.asarray(a, float), float(s)) for f, (a, s) in problem.axis_priors.items() if f in slot]
    n_cam_par = 6 * len(free)
    n_par = n_cam_par + nk + 3 * len(free_pts)
    free_idx = np.array([fidx[f] for f in free], dtype=int)

    def unpack(x: np.ndarray):
        R, C = R0.copy(), C0.copy()
        if len(free):
            dc = x[:n_cam_par].reshape(-1, 6)
            R[free_idx] = small_rotation(dc[:, :3]) @ R0[free_idx]
            C[free_idx] = C0[free_idx] + dc[:, 3:]
        K = _with_update(K0, names, x[n_cam_par: n_cam_par + nk]) if nk else K0
        X = np.asarray(problem.points, float).copy()
        X[free_pts] += x[n_cam_par + nk:].reshape(-1, 3)
        return R, C, K, X

    def fun(x: np.ndarray) -> np.ndarray:
        R, C, K, X = unpack(x)
        uv, _, _ = project(R[obs_f], C[obs_f], X[obs_p], K)
        r = uv - uv_obs
        e = np.linalg.norm(r, axis=1)
        scale = np.sqrt(huber_cost(e, delta)) / np.maximum(e, 1e-12)
        res = [(r * np.where(e > delta, scale, 1.0)[:, None]).ravel()]
        for f, c, s in priors:
            res.append((C[fidx[f]] - c) / s)
        for f, a, s in axes:
            res.append((R[fidx[f]][2] - a) / s)
        return np.concatenate(res)

    # Sparsity: each observation's two rows depend on its camera (6), the
    # intrinsics (nk) and its point (3).
    rows_l, cols_l = [], []
    obs_rows = np.arange(2 * M).reshape(M, 2)
    cam_k = np.array([slot.get(f, -1) for f in problem.obs_frame], dtype=int)
    has_cam = cam_k >= 0
    for j in range(6):
        for r in (0, 1):
            rows_l.append(obs_rows[has_cam, r])
            cols_l.append(6 * cam_k[has_cam] + j)
    for j in range(nk):
        for r in (0, 1):
            rows_l.append(obs_rows[:, r])
            cols_l.append(np.full(M, n_cam_par + j))
    ps = pslot[obs_p]
    has_pt = ps >= 0
    for j in range(3):
        for r in (0, 1):
            rows_l.append(obs_rows[has_pt, r])
            cols_l.append(n_cam_par + nk + 3 * ps[has_pt] + j)
    r0 = 2 * M
    for f, _, _ in priors:
        k = slot[f]
        for i in range(3):
            rows_l.append(np.full(1, r0 + i))
            cols_l.append(np.array([6 * k + 3 + i]))
        r0 += 3
    for f, _, _ in axes:
        k = slot[f]
        for i in range(3):
            rows_l.append(np.full(3, r0 + i))
            cols_l.append(np.arange(6 * k, 6 * k + 3))
        r0 += 3
    rows = np.concatenate(rows_l) if rows_l else np.zeros(0, int)
    cols = np.concatenate(cols_l) if cols_l else np.zeros(0, int)
    sparsity = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(r0, n_par))
    x0 = np.zeros(n_par)
    R, C, K, X = unpack(x0)
    uv, _, _ = project(R[obs_f], C[obs_f], X[obs_p], K)
    f0 = uv - uv_obs
    res = least_squares(
        fun, x0, jac_sparsity=sparsity, method="trf", loss="linear", x_scale="jac",
        max_nfev=2 * max(int(problem.max_iterations), 1), tr_solver="lsmr",
        tr_options={"atol": 1e-10, "btol": 1e-10}, ftol=1e-5, xtol=1e-10, gtol=1e-10,
    )
    R, C, K, X = unpack(res.x)
    uv, _, _ = project(R[obs_f], C[obs_f], X[obs_p], K)
    r_final = uv - uv_obs
    cam = problem.camera
    if nk:
        cam = dataclasses.replace(cam, **vars(K))
    return BASolution(
        poses={f: Pose(R=R[fidx[f]], C=C[fidx[f]]) for f in frames},
        points=X,
        camera=cam,
        residuals=r_final,
        iterations=int(res.nfev),
        rmse_initial=float(np.sqrt(np.mean((f0**2).sum(1)))) if M else float("nan"),
        rmse_final=float(np.sqrt(np.mean((r_final**2).sum(1)))) if M else float("nan"),
        converged=bool(res.success),
        seconds=time.perf_counter() - t0,
        message=str(res.message),
    )


class ScipyBundleAdjuster:
    """Solves a window with the chosen SciPy-based method."""

    def __init__(self, params: ScipyBundleParams, context: Any = None) -> None:
        if params.method not in ("schur", "trf"):
            from zedmap_gis.errors import ConfigError

            raise ConfigError(f"bundle_adjuster.method must be schur or trf, not {params.method!r}")
        self.params = params

    def solve(self, problem: BAProblem) -> BASolution:
        if self.params.method == "trf":
            return solve_trf(problem)
        from .schur_lm import solve_schur_lm

        return solve_schur_lm(problem)


@hookimpl
def zedmap_gis_bundle_adjusters() -> list[Implementation]:
    return [
        Implementation(
            name="scipy",
            stage="bundle_adjuster",
            factory=ScipyBundleAdjuster,
            params=ScipyBundleParams,
            requires=("scipy",),
            summary="Sparse Levenberg-Marquardt with Schur complement, Huber loss, GNSS priors "
            "(or SciPy least_squares with jac_sparsity).",
        )
    ]
