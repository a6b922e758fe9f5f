"""Every installed bundle-adjustment backend on the same synthetic windows.

The windows are nadir three- and four-camera strips (60 m above ground,
1000 x 750 px, f = 700 px, Brown distortion k1 = -0.02, k2 = 0.005) with
0.3 px pixel noise, about 2 % gross outliers and perturbed initial poses and
points. The tests are parametrised over what :func:`load_registry` finds
installed (plus the ``trf`` variant of the ``scipy`` backend), so a backend
whose optional package is missing is simply not listed.

Units: metres in the world frame (x east, y north, z up), pixels at the
observation resolution, world-to-camera rotations ``R`` with centres ``C``.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from zedmap_plugins.bundle.projection import small_rotation

from zedmap_gis.geometry import rotation_from_ypr, similarity_transform
from zedmap_gis.model import CameraModel, Pose
from zedmap_gis.plugins import load_registry
from zedmap_gis.stages import BAProblem, BASolution, StageContext

TRUE_CAMERA = CameraModel(1000, 750, 700.0, 700.0, 499.5, 374.5, k1=-0.02, k2=0.005)
NOISE_PX = 0.3


@dataclass
class SyntheticWindow:
    """A BA problem with its ground truth.

    ``inlier`` (M,) marks observations without a gross error and ``clean``
    (M,) the observations of points none of whose observations has one (the
    residuals of the others are bent by the outlier through the point, even
    with a robust loss); ``true_poses``,
    ``true_points`` (N, 3) and ``true_camera`` are what generated the pixels.
    """

    problem: BAProblem
    true_poses: dict[int, Pose]
    true_points: np.ndarray
    true_camera: CameraModel
    inlier: np.ndarray
    clean: np.ndarray


def make_window(
    n_cams: int = 3,
    n_points: int = 1500,
    seed: int = 0,
    case: str = "gnss",
    outlier_rate: float = 0.02,
    altitude: float = 60.0,
    baseline: float = 15.0,
    camera: CameraModel = TRUE_CAMERA,
) -> SyntheticWindow:
    """A synthetic nadir window.

    ``case``: ``"gnss"`` (nothing fixed, GNSS camera-centre priors with
    sigma 2 m / 3 m and optical-axis priors of 1 degree), ``"anchored"``
    (first camera fixed at its true pose, the points seen by it held fixed at
    their true positions, GNSS priors on the other cameras) or
    ``"intrinsics"`` (as ``"anchored"`` but the solver starts from a focal
    length 2 % too long and k1 = k2 = 0 and must estimate all three). Cameras fly north at ``altitude`` metres,
    ``baseline`` metres apart, with about a degree of attitude jitter.
    """
    rng = np.random.default_rng(seed)
    cam = camera
    poses: dict[int, Pose] = {}
    for i in range(n_cams):
        R = rotation_from_ypr(rng.normal(0, 1), -90 + rng.normal(0, 1), rng.normal(0, 1))
        poses[10 + i] = Pose(R, np.array([rng.normal(0, 0.3), baseline * i, altitude + rng.normal(0, 0.3)]))
    y_max = baseline * (n_cams - 1)
    pts = np.column_stack([
        rng.uniform(-35, 35, 3 * n_points),
        rng.uniform(-25, y_max + 25, 3 * n_points),
        rng.uniform(0, 8, 3 * n_points),
    ])
    obs_f, obs_p, obs_uv = [], [], []
    for f, p in poses.items():
        Xc = (pts - p.C) @ p.R.T
        uv = cam.project(Xc)
        ok = (Xc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height - 1)
        idx = np.nonzero(ok)[0]
        obs_f.append(np.full(len(idx), f))
        obs_p.append(idx)
        obs_uv.append(uv[idx] + rng.normal(0, NOISE_PX, (len(idx), 2)))
    of, op, ouv = np.concatenate(obs_f), np.concatenate(obs_p), np.vstack(obs_uv)
    counts = np.bincount(op, minlength=len(pts))
    cand = np.nonzero(counts >= 2)[0]
    chosen = np.sort(rng.choice(cand, size=min(n_points, len(cand)), replace=False))
    new_id = np.full(len(pts), -1)
    new_id[chosen] = np.arange(len(chosen))
    keep = new_id[op] >= 0
    of, op, ouv = of[keep], new_id[op[keep]], ouv[keep]
    X = pts[chosen]
    M = len(op)
    inlier = np.ones(M, bool)
    n_out = int(round(outlier_rate * M))
    bad = rng.choice(M, size=n_out, replace=False)
    ouv[bad] += rng.uniform(8, 40, (n_out, 1)) * rng.choice([-1, 1], (n_out, 2))
    inlier[bad] = False

    frames = sorted(poses)
    fixed: set[int] = set()
    fixed_points = np.zeros(len(X), bool)
    if case in ("anchored", "intrinsics"):
        fixed = {frames[0]}
        fixed_points[np.unique(op[of == frames[0]])] = True
    init: dict[int, Pose] = {}
    for f, p in poses.items():
        if f in fixed:
            init[f] = p
            continue
        w = rng.normal(0, np.radians(0.6), 3)
        init[f] = Pose(small_rotation(w) @ p.R, p.C + rng.normal(0, 1.5, 3))
    X0 = X + rng.normal(0, 0.5, X.shape)
    X0[fixed_points] = X[fixed_points]
    sig = np.array([2.0, 2.0, 3.0])
    priors = {f: (poses[f].C + rng.normal(0, sig), sig.copy()) for f in frames if f not in fixed}
    axis = {f: (poses[f].R[2].copy(), float(np.radians(1.0))) for f in frames} if not fixed else {}
    camera0 = cam
    refine: tuple[str, ...] = ()
    if case == "intrinsics":
        camera0 = dataclasses.replace(cam, fx=cam.fx * 1.02, fy=cam.fy * 1.02, k1=0.0, k2=0.0)
        refine = ("f", "k1", "k2")
    problem = BAProblem(
        camera=camera0,
        poses=init,
        fixed=fixed,
        priors=priors,
        points=X0,
        obs_frame=of,
        obs_point=op,
        obs_uv=ouv,
        huber_px=1.5,
        max_iterations=100,
        refine_intrinsics=refine,
        fixed_points=fixed_points,
        axis_priors=axis,
    )
    dirty = np.zeros(len(X), bool)
    dirty[op[~inlier]] = True
    return SyntheticWindow(problem, poses, X, cam, inlier, ~dirty[op])


# --------------------------------------------------------------------------
# The backends under test: every installed bundle_adjuster, plus scipy's trf
# --------------------------------------------------------------------------
def _installed() -> list[Any]:
    reg = load_registry()
    out = []
    for r in reg.all("bundle_adjuster"):
        if not r.impl.available():
            continue
        params = r.impl.params_type()
        out.append(pytest.param((r.impl.name, params), id=r.impl.name))
        if r.impl.name == "scipy":
            out.append(pytest.param(("scipy", dataclasses.replace(params, method="trf")), id="scipy-trf"))
    return out


BACKENDS = _installed()


@pytest.fixture(params=BACKENDS)
def adjuster(request: pytest.FixtureRequest, tmp_path: Path) -> Any:
    name, params = request.param
    return load_registry().create("bundle_adjuster", name, params, StageContext(out_dir=tmp_path))


_CACHE: dict[tuple, SyntheticWindow] = {}


def window(**kw: Any) -> SyntheticWindow:
    """The same synthetic window for every backend (generated once)."""
    key = tuple(sorted(kw.items()))
    if key not in _CACHE:
        _CACHE[key] = make_window(**kw)
    return _CACHE[key]


def obs_rmse(sol: BASolution, mask: np.ndarray) -> float:
    """RMSE (pixels) of the solution's residuals on the observations in ``mask``."""
    r = sol.residuals[mask]
    return float(np.sqrt(np.mean((r**2).sum(1))))


def check_reported(sol: BASolution, problem: BAProblem) -> None:
    """What every backend must report: iterations, time, RMSEs, residuals, all frames."""
    assert isinstance(sol, BASolution)
    assert set(sol.poses) == set(problem.poses)
    assert sol.points.shape == problem.points.shape
    assert sol.residuals.shape == (len(problem.obs_point), 2)
    assert isinstance(sol.iterations, int) and sol.iterations >= 1
    assert np.isfinite(sol.seconds) and sol.seconds > 0
    assert np.isfinite(sol.rmse_initial) and np.isfinite(sol.rmse_final)
    # rmse_final is sqrt(mean |r|^2) of the returned residuals, which are the
    # shared projection of the returned state (same definition for every backend).
    from zedmap_plugins.bundle.gtsam_ba import reprojection_residuals

    r = reprojection_residuals(problem, sol.poses, sol.points, sol.camera)
    np.testing.assert_allclose(sol.residuals, r, atol=1e-6)
    assert sol.rmse_final == pytest.approx(float(np.sqrt(np.mean((r**2).sum(1)))), rel=1e-9)


def prior_oracle(w: SyntheticWindow) -> dict[int, np.ndarray]:
    """Camera centres (metres) of the *true* geometry placed by the priors alone.

    The 7-parameter similarity ``X' = s R (X - o) + o + t`` (``o`` the true
    centres' centroid) minimising the problem's GNSS and axis prior terms
    ``|(C' - C0)/sigma|^2 + |(R' e_z - a0)/sigma|^2``: where a perfect BA would
    put the cameras, given that reprojection error fixes the shape only.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    p = w.problem
    frames = sorted(w.true_poses)
    o = np.mean([w.true_poses[f].C for f in frames], axis=0)

    def res(x: np.ndarray) -> np.ndarray:
        s, R, t = np.exp(x[0]), Rotation.from_rotvec(x[1:4]).as_matrix(), x[4:]
        out = []
        for f, (c0, sig) in p.priors.items():
            out.append((s * R @ (w.true_poses[f].C - o) + o + t - c0) / sig)
        for f, (a0, sig) in p.axis_priors.items():
            out.append((R @ w.true_poses[f].R[2] - a0) / sig)
        return np.concatenate(out)

    x = least_squares(res, np.zeros(7), method="lm").x
    s, R, t = np.exp(x[0]), Rotation.from_rotvec(x[1:4]).as_matrix(), x[4:]
    return {f: s * R @ (w.true_poses[f].C - o) + o + t for f in frames}


# --------------------------------------------------------------------------
# (a) nothing fixed: GNSS camera-centre priors and optical-axis priors
# --------------------------------------------------------------------------
def test_gnss_priors_nothing_fixed(adjuster: Any) -> None:
    w = window(n_cams=3, n_points=800, case="gnss", seed=3)
    sol = adjuster.solve(w.problem)
    check_reported(sol, w.problem)
    assert sol.converged, sol.message
    assert sol.rmse_final < sol.rmse_initial
    assert obs_rmse(sol, w.clean) <= 0.35  # pixel noise 0.3 per axis
    # The metric frame comes from three noisy GNSS fixes (sigma 2 m / 3 m), so
    # the centres are only as good as GNSS; but they must be where the priors
    # put the true shape: within 0.5 m of the oracle (truth placed by the priors).
    oracle = prior_oracle(w)
    for f, p in w.true_poses.items():
        assert np.linalg.norm(sol.poses[f].C - oracle[f]) < 0.5
        assert np.linalg.norm(sol.poses[f].C - p.C) < 3.0 * 3.0
        # The tilt from the 1-degree axis priors plus the images.
        cos = float(np.dot(sol.poses[f].R[2], p.R[2]))
        assert np.degrees(np.arccos(min(cos, 1.0))) < 1.0
    # The shape is the images': points after a similarity fit within 0.2 m
    # (two-view depth noise alone is ~0.1 m: Z^2 / (B f) * 0.3 px at 55 m).
    good = np.unique(w.problem.obs_point[w.clean])
    s, R, t = similarity_transform(sol.points[good], w.true_points[good])
    aligned = s * sol.points[good] @ R.T + t
    assert float(np.sqrt(np.mean(((aligned - w.true_points[good]) ** 2).sum(1)))) < 0.2


# --------------------------------------------------------------------------
# (b) one fixed anchor camera + fixed tie-points: scale follows the anchors
# --------------------------------------------------------------------------
def test_anchored_scale_follows_fixed_points(adjuster: Any) -> None:
    w = window(n_cams=4, n_points=1000, case="anchored", seed=4)
    p = w.problem
    sol = adjuster.solve(p)
    check_reported(sol, p)
    assert sol.converged, sol.message
    assert sol.rmse_final < sol.rmse_initial
    (f0,) = p.fixed
    assert np.array_equal(sol.poses[f0].R, p.poses[f0].R)
    assert np.array_equal(sol.poses[f0].C, p.poses[f0].C)
    assert np.array_equal(sol.points[p.fixed_points], p.points[p.fixed_points])
    frames = sorted(w.true_poses)
    for f in frames:
        assert np.linalg.norm(sol.poses[f].C - w.true_poses[f].C) < 0.1  # metres
    true_b = np.linalg.norm(w.true_poses[frames[-1]].C - w.true_poses[frames[0]].C)
    est_b = np.linalg.norm(sol.poses[frames[-1]].C - sol.poses[frames[0]].C)
    assert abs(est_b / true_b - 1.0) < 1e-3
    free_obs = ~p.fixed_points[p.obs_point]
    assert obs_rmse(sol, w.clean & free_obs) <= 0.35
    # A point held at its true position keeps the full noise: sqrt(2) * 0.3 px.
    assert obs_rmse(sol, w.clean & ~free_obs) <= 1.1 * np.sqrt(2.0) * NOISE_PX


# --------------------------------------------------------------------------
# (c) shared intrinsics: focal scale, k1 and k2 are recovered
# --------------------------------------------------------------------------
def test_intrinsics_refinement(adjuster: Any) -> None:
    w = window(n_cams=3, n_points=1000, case="intrinsics", seed=3)
    p = w.problem
    sol = adjuster.solve(p)
    check_reported(sol, p)
    assert sol.converged, sol.message
    assert sol.rmse_final < sol.rmse_initial
    cam, true = sol.camera, w.true_camera
    assert cam.fx == pytest.approx(true.fx, rel=1e-3)
    assert cam.fy / cam.fx == pytest.approx(p.camera.fy / p.camera.fx, rel=1e-9)
    assert cam.k1 == pytest.approx(true.k1, abs=2e-3)
    assert cam.k2 == pytest.approx(true.k2, abs=2e-3)
    # The distortion itself: radial displacement at the image corner within 0.2 px.
    r = np.hypot(true.cx / true.fx, true.cy / true.fy)
    r_true = true.fx * r * (true.k1 * r**2 + true.k2 * r**4)
    r_est = cam.fx * r * (cam.k1 * r**2 + cam.k2 * r**4)
    assert abs(r_est - r_true) < 0.2
    assert obs_rmse(sol, w.clean & ~p.fixed_points[p.obs_point]) <= 0.35


# --------------------------------------------------------------------------
# Degenerate problems: a result (or a clear error), never a hang
# --------------------------------------------------------------------------
def _solve_with_timeout(adjuster: Any, problem: BAProblem, seconds: float) -> tuple[Any, Any]:
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["sol"] = adjuster.solve(problem)
        except Exception as exc:
            out["err"] = exc

    th = threading.Thread(target=run, daemon=True)
    t0 = time.perf_counter()
    th.start()
    th.join(seconds)
    assert not th.is_alive(), f"solve did not return within {seconds} s"
    assert time.perf_counter() - t0 < seconds
    return out.get("sol"), out.get("err")


@pytest.mark.parametrize("kind", ["five-points", "no-observations"])
def test_degenerate_problem(adjuster: Any, kind: str) -> None:
    p = make_window(n_cams=2, n_points=5, case="gnss", seed=1, outlier_rate=0.0).problem
    if kind == "no-observations":
        p = dataclasses.replace(p, points=np.zeros((0, 3)), obs_frame=np.zeros(0, int),
                                obs_point=np.zeros(0, int), obs_uv=np.zeros((0, 2)),
                                fixed_points=np.zeros(0, bool))
    sol, err = _solve_with_timeout(adjuster, p, 30.0)
    if err is not None:  # allowed: a clear error the window solver turns into a fallback
        assert str(err).strip()
        return
    assert isinstance(sol, BASolution)
    assert set(sol.poses) == set(p.poses)
    assert sol.points.shape == p.points.shape
    if kind == "no-observations":
        # Nothing to adjust: the window solver must not accept this as a good window.
        assert not (sol.converged and np.isfinite(sol.rmse_final))
    elif sol.converged:
        assert np.isfinite(sol.rmse_final)


# --------------------------------------------------------------------------
# k3: honoured, or refused with a clear message (never silently dropped)
# --------------------------------------------------------------------------
def test_k3_camera_is_honoured_or_refused(adjuster: Any) -> None:
    cam = dataclasses.replace(TRUE_CAMERA, k3=0.01)
    w = make_window(n_cams=3, n_points=600, case="anchored", seed=5, camera=cam)
    sol = adjuster.solve(w.problem)
    assert isinstance(sol, BASolution)
    if not sol.converged:
        assert "k3" in sol.message
        return
    assert obs_rmse(sol, w.clean & ~w.problem.fixed_points[w.problem.obs_point]) <= 0.35
    assert sol.camera.k3 == cam.k3


def test_listing_plugins_imports_no_solver_package() -> None:
    code = ("import sys; from zedmap_gis.plugins import load_registry; load_registry().describe(); "
            "print(sorted(m for m in ('gtsam', 'pycolmap') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    names = load_registry().names("bundle_adjuster")
    assert {"scipy", "gtsam", "colmap"} <= set(names)


def test_projection_jacobians_of_every_intrinsic() -> None:
    """The shared projection's intrinsic columns (principal point, radial and tangential
    distortion) against finite differences, in pixels per unit."""
    import dataclasses as dc

    from zedmap_plugins.bundle.projection import INTRINSIC_NAMES, Intrinsics, project

    rng = np.random.default_rng(5)
    M = 64
    R = np.broadcast_to(small_rotation(np.array([0.02, -0.01, 0.03])), (M, 3, 3)).copy()
    C = np.zeros((M, 3))
    X = np.column_stack([rng.normal(0, 4, (M, 2)), rng.uniform(8, 12, M)])
    K = Intrinsics(800.0, 800.0, 400.0, 300.0, -0.1, 0.05, 0.001, -0.002, 0.01)
    names = tuple(n for n in INTRINSIC_NAMES if n != "f")
    assert set(names) == {"k1", "k2", "k3", "cx", "cy", "p1", "p2"}
    uv, _, J = project(R, C, X, K, jacobians=True, refine=names)
    for i, n in enumerate(names):
        h = 1e-6
        uv2, _, _ = project(R, C, X, dc.replace(K, **{n: getattr(K, n) + h}))
        assert np.abs((uv2 - uv) / h - J["intr"][:, :, i]).max() < 1e-4, n


def test_principal_point_and_tangential_distortion_are_recovered() -> None:
    """The scipy backend estimates the principal point and p1, p2 shared by a window's frames."""
    from zedmap_plugins.bundle.scipy_ba import ScipyBundleAdjuster, ScipyBundleParams

    w = window(n_cams=3, n_points=1000, case="intrinsics", seed=3)
    true = dataclasses.replace(w.true_camera, cx=w.true_camera.cx + 6.0, cy=w.true_camera.cy - 4.0,
                               p1=0.002, p2=-0.001)
    p = w.problem
    # Observations made by the true camera (principal point and tangential terms included).
    from zedmap_plugins.bundle.projection import project
    from zedmap_plugins.bundle.schur_lm import intrinsics_of

    Rm = np.stack([w.true_poses[f].R for f in p.obs_frame])
    Cm = np.stack([w.true_poses[f].C for f in p.obs_frame])
    uv, _, _ = project(Rm, Cm, w.true_points[p.obs_point], intrinsics_of(true))
    problem = dataclasses.replace(p, obs_uv=uv, refine_intrinsics=("f", "k1", "k2", "cx", "cy", "p1", "p2"))
    sol = ScipyBundleAdjuster(ScipyBundleParams()).solve(problem)
    assert sol.converged, sol.message
    assert abs(sol.camera.cx - true.cx) < 0.5 and abs(sol.camera.cy - true.cy) < 0.5
    assert abs(sol.camera.p1 - true.p1) < 3e-4 and abs(sol.camera.p2 - true.p2) < 3e-4
