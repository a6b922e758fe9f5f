"""Sparse Levenberg-Marquardt bundle adjustment with a Schur complement on the points.

Cost (paper Eq. 2, plus priors)::

    sum_obs rho_huber(|uv_obs - pi(K, R_f (X_p - C_f))|)
      + sum_frames |(C_f - C_prior) / sigma|^2 + sum_frames |(axis_f - axis_prior) / sigma|^2

Robustness by iteratively reweighted least squares (Huber weights on the 2D
residual norm). Each iteration builds the normal equations block-wise:
``U`` (cameras + shared intrinsics, small and dense), ``V`` (3x3 per point),
``W`` (camera-point coupling), eliminates the points (reduced camera system
``S = U - W V^-1 W^T``), solves for the cameras and back-substitutes.
Everything is vectorised over observations; nothing loops in Python over points.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from zedmap_gis.model import CameraModel, Pose
from zedmap_gis.stages import BAProblem, BASolution

from .projection import Intrinsics, project, small_rotation


def intrinsics_of(camera: CameraModel) -> Intrinsics:
    return Intrinsics(camera.fx, camera.fy, camera.cx, camera.cy, camera.k1, camera.k2,
                      camera.p1, camera.p2, camera.k3)


def _with_update(K: Intrinsics, names: tuple[str, ...], values: np.ndarray) -> Intrinsics:
    out = Intrinsics(**vars(K))
    for n, v in zip(names, values):
        if n == "f":
            out.fx, out.fy = K.fx * (1.0 + v), K.fy * (1.0 + v)
        else:  # principal point and distortion: additive
            setattr(out, n, getattr(K, n) + v)
    return out


def huber_cost(e: np.ndarray, delta: float) -> np.ndarray:
    """Huber rho of residual norms ``e`` (same scale as e^2 for small e)."""
    return np.where(e <= delta, e * e, 2.0 * delta * e - delta * delta)


@dataclass
class _State:
    R: np.ndarray  # (F, 3, 3)
    C: np.ndarray  # (F, 3)
    X: np.ndarray  # (N, 3)
    K: Intrinsics


def solve_schur_lm(problem: BAProblem) -> BASolution:
    """Solve a :class:`BAProblem` with Levenberg-Marquardt + Schur complement."""
    t0 = time.perf_counter()
    frames = sorted(problem.poses)
    fidx = {f: i for i, f in enumerate(frames)}
    F = len(frames)
    free_frames = [f for f in frames if f not in problem.fixed]
    cam_slot = np.full(F, -1)
    for k, f in enumerate(free_frames):
        cam_slot[fidx[f]] = k
    n_cam = len(free_frames)
    names = tuple(problem.refine_intrinsics)
    nk = len(names)
    na = 6 * n_cam + nk

    N = len(problem.points)
    fixed_pts = (
        np.zeros(N, bool) if problem.fixed_points is None else np.asarray(problem.fixed_points, bool)
    )
    obs_f = np.array([fidx[f] for f in problem.obs_frame], dtype=int)
    obs_p = np.asarray(problem.obs_point, dtype=int)
    uv_obs = np.asarray(problem.obs_uv, dtype=float)
    M = len(obs_p)
    point_free = ~fixed_pts
    pslot = np.full(N, -1)
    pslot[point_free] = np.arange(int(point_free.sum()))
    n_pts = int(point_free.sum())
    obs_cam = cam_slot[obs_f]  # -1 when the camera is fixed
    obs_ps = pslot[obs_p]  # -1 when the point is fixed
    # Aggregation of per-observation blocks to points.
    has_p = obs_ps >= 0
    agg = sp.csr_matrix(
        (np.ones(int(has_p.sum())), (obs_ps[has_p], np.nonzero(has_p)[0])), shape=(n_pts, M)
    )

    priors = [(fidx[f], np.asarray(c0, float), np.asarray(s, float))
              for f, (c0, s) in problem.priors.items() if f in fidx and f not in problem.fixed]
    axis_priors = [(fidx[f], np.asarray(a, float), float(s))
                   for f, (a, s) in problem.axis_priors.items() if f in fidx and f not in problem.fixed]

    state = _State(
        R=np.stack([problem.poses[f].R for f in frames]).astype(float),
        C=np.stack([problem.poses[f].C for f in frames]).astype(float),
        X=np.asarray(problem.points, dtype=float).copy(),
        K=intrinsics_of(problem.camera),
    )
    K0 = state.K
    kvals = np.zeros(nk)
    delta = float(problem.huber_px)

    def residuals(s: _State, K: Intrinsics, jac: bool):
        uv, z, J = project(s.R[obs_f], s.C[obs_f], s.X[obs_p], K, jacobians=jac, refine=names)
        r = uv - uv_obs
        return r, z, J

    def prior_terms(s: _State):
        res, blocks = [], []
        for i, c0, sig in priors:
            res.append((s.C[i] - c0) / sig)
            blocks.append(("center", i, np.diag(1.0 / sig)))
        ez = np.array([0.0, 0.0, 1.0])
        skew_ez = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        for i, a0, sig in axis_priors:
            axis = s.R[i].T @ ez
            res.append((axis - a0) / sig)
            blocks.append(("rot", i, s.R[i].T @ skew_ez / sig))
        return res, blocks

    def total_cost(s: _State, K: Intrinsics) -> tuple[float, np.ndarray]:
        r, z, _ = residuals(s, K, False)
        e = np.linalg.norm(r, axis=1)
        cost = float(huber_cost(e, delta).sum())
        cost += 1e6 * float((z <= 0).sum())  # points behind a camera are not allowed
        pr, _ = prior_terms(s)
        cost += float(sum((p * p).sum() for p in pr))
        return cost, r

    cost, r0 = total_cost(state, state.K)
    rmse_initial = float(np.sqrt(np.mean((r0**2).sum(1)))) if M else float("nan")
    lam = 1e-3
    nu = 2.0
    iterations = 0
    converged = False
    message = ""
    for it in range(problem.max_iterations):
        iterations = it + 1
        r, _z, J = residuals(state, state.K, True)
        if "f" in names:  # the parameter is the relative focal change: d u / d v = fx0 xd
            j = names.index("f")
            J["intr"][:, :, j] /= 1.0 + kvals[j]
        e = np.linalg.norm(r, axis=1)
        w = np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-12))
        # Camera block Jacobian per observation: (M, 2, na)
        Ja = np.zeros((M, 2, na))
        cm = obs_cam >= 0
        if n_cam:
            rows = np.nonzero(cm)[0]
            base = 6 * obs_cam[cm]
            for k in range(3):
                Ja[rows, :, base + k] = J["rot"][cm, :, k]
                Ja[rows, :, base + 3 + k] = J["center"][cm, :, k]
        if nk:
            Ja[:, :, 6 * n_cam:] = J["intr"]
        Jb = J["point"]
        wr = w[:, None] * r
        # The normal equations' blocks as BLAS products (faster than einsum's generic loops).
        wJa = w[:, None, None] * Ja
        Ja2 = Ja.reshape(-1, na)
        U = wJa.reshape(-1, na).T @ Ja2
        ga = Ja2.T @ wr.reshape(-1)
        pr, pblocks = prior_terms(state)
        for res, (kind, i, blk) in zip(pr, pblocks):
            slot = cam_slot[i]
            off = 6 * slot + (0 if kind == "rot" else 3)
            U[off:off + 3, off:off + 3] += blk.T @ blk
            ga[off:off + 3] += blk.T @ res
        if n_pts:
            Vo = np.matmul((w[:, None, None] * Jb).transpose(0, 2, 1), Jb).reshape(M, 9)
            V = (agg @ Vo).reshape(n_pts, 3, 3)
            gbo = np.matmul(Jb.transpose(0, 2, 1), wr[:, :, None])[:, :, 0]
            gb = agg @ gbo
            Wo = np.matmul(wJa.transpose(0, 2, 1), Jb).reshape(M, na * 3)
            W = (agg @ Wo).reshape(n_pts, na, 3)
        accepted = False
        for _ in range(20):
            dU = np.diag(U) + 1e-9
            Ud = U + lam * np.diag(dU)
            if n_pts:
                dV = np.diagonal(V, axis1=1, axis2=2) + 1e-9
                Vd = V + lam * (dV[:, :, None] * np.eye(3))
                try:
                    Vinv = np.linalg.inv(Vd)
                except np.linalg.LinAlgError:
                    lam *= nu
                    nu *= 2.0
                    continue
                WV = np.matmul(W, Vinv)  # (n, na, 3)
                WV2 = WV.transpose(1, 0, 2).reshape(na, -1)
                S = Ud - WV2 @ W.transpose(1, 0, 2).reshape(na, -1).T
                rhs = -(ga - WV2 @ gb.reshape(-1))
            else:
                S, rhs = Ud, -ga
            try:
                da = cho_solve(cho_factor(S), rhs) if na else np.zeros(0)
            except LinAlgError:
                lam *= nu
                nu *= 2.0
                continue
            db = np.matmul(Vinv, (-gb - np.matmul(W.transpose(0, 2, 1), da))[:, :, None])[:, :, 0] if n_pts else None
            # Decrease predicted by the (damped) quadratic model, in units of ``cost`` (= 2 F).
            pred = lam * float(dU @ (da * da)) - float(ga @ da)
            if n_pts:
                pred += lam * float((dV * db * db).sum()) - float((gb * db).sum())
            new = _State(state.R.copy(), state.C.copy(), state.X.copy(), state.K)
            if n_cam:
                dc = da[: 6 * n_cam].reshape(n_cam, 6)
                idx = np.array([fidx[f] for f in free_frames])
                new.R[idx] = small_rotation(dc[:, :3]) @ state.R[idx]
                new.C[idx] = state.C[idx] + dc[:, 3:]
            new_k = kvals + (da[6 * n_cam:] if nk else 0.0)
            new.K = _with_update(K0, names, new_k) if nk else state.K
            if n_pts:
                new.X[point_free] = state.X[point_free] + db
            new_cost, _ = total_cost(new, new.K)
            rho = (cost - new_cost) / pred if pred > 0 else -1.0
            if new_cost < cost and rho > 0:
                rel = (cost - new_cost) / max(cost, 1e-12)
                state, cost, kvals = new, new_cost, (new_k if nk else kvals)
                # Nielsen's damping update: shrink fast when the model predicts well.
                lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 1e-12)
                nu = 2.0
                accepted = True
                cam_step = float(np.abs(dc[:, 3:]).max()) if n_cam else 0.0
                rot_step = float(np.abs(dc[:, :3]).max()) if n_cam else 0.0
                k_step = float(np.abs(da[6 * n_cam:]).max()) if nk else 0.0
                # Converged when the cameras (and intrinsics) have stopped and the cost is
                # nearly flat: a GNSS-only direction can creep while the cost barely moves,
                # and points with a gross outlier creep under IRLS without moving the cameras.
                small = cam_step < 1e-3 and rot_step < 2e-6 and k_step < 1e-6
                if (rel < 1e-4 and small) or rel < 1e-12:
                    converged = True
                break
            lam *= nu
            nu *= 2.0
        if not accepted:
            converged = True  # no descent direction left: at a minimum
            message = "no further decrease"
            break
        if converged:
            break
    r_final, _, _ = residuals(state, state.K, False)
    rmse_final = float(np.sqrt(np.mean((r_final**2).sum(1)))) if M else float("nan")
    cam = problem.camera
    if nk:
        import dataclasses

        cam = dataclasses.replace(cam, **vars(state.K))
    poses = {f: Pose(R=state.R[fidx[f]], C=state.C[fidx[f]]) for f in frames}
    return BASolution(
        poses=poses,
        points=state.X,
        camera=cam,
        residuals=r_final,
        iterations=iterations,
        rmse_initial=rmse_initial,
        rmse_final=rmse_final,
        converged=converged,
        seconds=time.perf_counter() - t0,
        message=message,
    )
