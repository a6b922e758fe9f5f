"""Geometric verification of putative matches: essential-matrix RANSAC with known intrinsics.

Pixel frames: keypoints (:class:`~zedmap_gis.model.Features`) are distorted
pixels of the *full-resolution* frame; the RANSAC threshold ``threshold_px``
is in pixels at the *matching resolution* (the full-resolution frame scaled
by ``scale``), measured on undistorted points (Sampson distance).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..model import CameraModel, Features


def _hypotheses() -> list[tuple[int, float]]:
    """(OpenCV method, threshold factor) of the RANSAC runs that propose essential matrices.

    The largest *epipolar* consensus is not always the right pose: on nadir
    images of nearly flat ground, with guessed intrinsics (unmodelled lens
    distortion, rolling shutter) or coarse keypoints, a forward-motion or
    low-parallax solution often explains about as many matches within a pixel
    as the true motion, but puts part of them behind the cameras, and one
    RANSAC run lands on either. So several runs propose essential matrices and
    :func:`verify_pair` keeps the one with most inliers *in front of both
    cameras* at the requested threshold. The runs: OpenCV's USAC
    (``USAC_ACCURATE``, graph-cut RANSAC with local optimisation, at 3 and 1 x
    the threshold; ``USAC_MAGSAC``, MAGSAC++) and classic RANSAC at 2 x, a
    diverse set that finds the right pose far more often than one run
    (docs/tuning.md#matching). Without USAC: plain RANSAC at 3, 1 and 2 x. The first (loosest) run also
    rejects hopeless pairs early (see :func:`verify_pair`).
    """
    accurate = getattr(cv2, "USAC_ACCURATE", None)
    magsac = getattr(cv2, "USAC_MAGSAC", None)
    if accurate is None or magsac is None:
        return [(cv2.RANSAC, 3.0), (cv2.RANSAC, 1.0), (cv2.RANSAC, 2.0)]
    return [(accurate, 3.0), (accurate, 1.0), (magsac, 1.0), (cv2.RANSAC, 2.0)]


@dataclass
class PairMatches:
    """Verified matches between frames ``frames = (a, b)`` (stream indices).

    ``inliers`` (K, 2) int: keypoint indices into ``a`` and ``b`` that are
    RANSAC inliers of ``E`` and lie in front of both cameras. ``E`` is the
    essential matrix (``x_b^T E x_a = 0`` on normalised undistorted rays);
    ``R``, ``t`` the relative pose mapping camera ``a``'s frame to ``b``'s,
    ``X_b = R @ X_a + t`` with ``|t| = 1`` (scale unknown). ``n_putative`` the
    matches tested, ``inlier_ratio = len(inliers) / n_putative``.
    ``median_parallax_deg`` the median angle between the two rays of an
    inlier (low values mean a weak baseline). ``threshold_px`` and ``scale``
    record the threshold (matching-resolution pixels) and the matching scale.
    ``ok`` is false, with ``reason``, when the pair is unusable (too few
    putative matches or inliers, no essential matrix).
    """

    frames: tuple[int, int]
    inliers: np.ndarray
    E: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    n_putative: int = 0
    inlier_ratio: float = 0.0
    median_parallax_deg: float = float("nan")
    ok: bool = False
    reason: str = ""
    threshold_px: float = 1.0
    scale: float = 1.0
    seconds: float = 0.0
    info: dict[str, float] = field(default_factory=dict)

    @property
    def n_inliers(self) -> int:
        return len(self.inliers)


@dataclass
class _Proposal:
    """A scored essential matrix: its pose, inliers in front of both cameras (indices
    into the matches), their parallax (radians) and all its epipolar inliers."""

    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    parallax: np.ndarray
    epipolar: np.ndarray


def _empty(frames: tuple[int, int], n: int, reason: str, **kw: float) -> PairMatches:
    return PairMatches(
        frames=frames,
        inliers=np.zeros((0, 2), dtype=np.int64),
        n_putative=n,
        ok=False,
        reason=reason,
        **kw,  # type: ignore[arg-type]
    )


def verify_pair(
    a: Features,
    b: Features,
    matches: np.ndarray,
    camera: CameraModel,
    threshold_px: float = 1.0,
    *,
    scale: float = 0.5,
    min_inliers: int = 50,
    prob: float = 0.999,
    max_iters: int = 2000,
) -> PairMatches:
    """Essential-matrix RANSAC and relative pose for putative ``matches`` (K, 2).

    ``camera`` is the full-resolution camera of both frames (keypoints are
    full-resolution distorted pixels). Keypoints are undistorted to rays with
    ``camera.pixel_rays`` and expressed as ideal pixels of ``camera`` scaled by
    ``scale`` (the matching resolution), where the Sampson-distance threshold
    ``threshold_px`` applies.

    ``cv2.findEssentialMat`` (USAC when this OpenCV has it, else RANSAC;
    confidence ``prob``) proposes essential matrices from a few runs (see
    :func:`_hypotheses`); each proposal's pose is the one of its four
    decompositions with most points in front of both cameras, and the
    proposal with most inliers *in front of both cameras* wins. Inliers are
    the matches within ``threshold_px`` of that ``E`` and in front of both
    cameras (or too close to parallel to tell). A pair with fewer than
    ``min_inliers`` inliers is returned with ``ok=False``; so is one where the
    first, loosest run (3 x ``threshold_px``) explains fewer than
    ``min_inliers`` matches, without the other runs. ``max_iters`` caps each
    run (2000 iterations find a 5-point sample at 0.999 confidence down to
    ~32 % inliers). ``info`` holds the number of proposals, the epipolar
    inliers and those of them behind the cameras.
    """
    t0 = time.perf_counter()
    frames = (int(a.frame), int(b.frame))
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    n = len(matches)
    common = {"threshold_px": float(threshold_px), "scale": float(scale)}
    need = max(5, int(min_inliers))
    if n < need:
        out = _empty(frames, n, f"{n} putative matches, fewer than {need}", **common)
        out.seconds = time.perf_counter() - t0
        return out

    ray_a = camera.pixel_rays(np.asarray(a.keypoints, dtype=np.float64)[matches[:, 0]])
    ray_b = camera.pixel_rays(np.asarray(b.keypoints, dtype=np.float64)[matches[:, 1]])
    cam_s = camera.scaled(scale)
    K = np.array([[cam_s.fx, 0.0, cam_s.cx], [0.0, cam_s.fy, cam_s.cy], [0.0, 0.0, 1.0]])
    pa = (ray_a[:, :2] * [cam_s.fx, cam_s.fy] + [cam_s.cx, cam_s.cy]).astype(np.float64)
    pb = (ray_b[:, :2] * [cam_s.fx, cam_s.fy] + [cam_s.cx, cam_s.cy]).astype(np.float64)

    # Angular noise level of one ray: rays whose parallax is below it cannot be
    # told in front of or behind the cameras, so they never veto a pose.
    eps = 2.0 * float(threshold_px) / max(cam_s.fx, cam_s.fy)
    f_s = 0.5 * (cam_s.fx + cam_s.fy)
    best: _Proposal | None = None
    n_hyp = 0
    errors: list[str] = []

    def propose(method: int, factor: float, subset: np.ndarray | None = None) -> int:
        """Run one estimator (on ``subset`` of the matches, or all), score its
        essential matrices on all matches; returns the largest number of matches
        within ``factor * threshold_px`` of one of them."""
        nonlocal best, n_hyp
        sel = slice(None) if subset is None else subset
        try:
            E_all, _ = cv2.findEssentialMat(
                pa[sel], pb[sel], K, method=method, prob=prob,
                threshold=float(threshold_px) * factor, maxIters=max_iters,
            )
        except cv2.error as exc:
            errors.append(str(exc.err))
            return 0
        if E_all is None or E_all.shape[0] < 3:
            return 0
        loose = 0
        for r in range(0, E_all.shape[0] - 2, 3):
            E = np.asarray(E_all[r : r + 3], dtype=np.float64)
            n_hyp += 1
            err = sampson_distance(E, ray_a, ray_b) * f_s
            loose = max(loose, int((err < threshold_px * factor).sum()))
            epi = np.flatnonzero(err < threshold_px)
            if len(epi) < 5:
                continue
            R, t, front, parallax = choose_pose(E, ray_a[epi], ray_b[epi], eps)
            good = front | (parallax < eps)
            if best is None or good.sum() > len(best.inliers):
                best = _Proposal(E, R, t, epi[good], parallax[good], epi)
        return loose

    for k, (method, factor) in enumerate(_hypotheses()):
        loose = propose(method, factor)
        if k == 0 and loose < need:
            # Even at the loosest threshold no essential matrix explains enough
            # matches: the pair does not overlap (or the matches are noise).
            out = _empty(frames, n, f"only {loose} matches fit an essential matrix within "
                         f"{factor * threshold_px:g} px, fewer than {need}", **common)
            out.seconds = time.perf_counter() - t0
            return out
    # A pose that puts many of its own epipolar inliers behind the cameras is
    # suspect: a wrong solution that splits the true matches into "front" and
    # "behind". Those behind (and all matches it does not explain) then
    # propose again, on their own.
    if best is not None and len(best.epipolar) - len(best.inliers) > 0.1 * len(best.epipolar):
        behind = np.setdiff1d(best.epipolar, best.inliers)
        rest = np.setdiff1d(np.arange(n), best.inliers)
        for subset in (behind, rest):
            if len(subset) >= 10:
                propose(_hypotheses()[1][0], 1.0, subset)
    if best is None:
        why = f"essential matrix estimation failed ({errors[0]})" if errors else "no essential matrix found"
        out = _empty(frames, n, why, **common)
        out.seconds = time.perf_counter() - t0
        return out
    E, R, t, inl, parallax = best.E, best.R, best.t, best.inliers, best.parallax
    inliers = matches[inl]
    median_parallax = float(np.degrees(np.median(parallax))) if len(inl) else float("nan")
    info = {
        "hypotheses": float(n_hyp),
        "epipolar_inliers": float(len(best.epipolar)),
        "behind_cameras": float(len(best.epipolar) - len(inl)),
    }

    k = len(inliers)
    ok = k >= need
    reason = "" if ok else f"{k} inliers, fewer than {need}"
    return PairMatches(
        frames=frames,
        inliers=inliers,
        E=E,
        R=R,
        t=t,
        n_putative=n,
        inlier_ratio=k / n,
        median_parallax_deg=median_parallax,
        ok=ok,
        reason=reason,
        seconds=time.perf_counter() - t0,
        info=info,
        **common,
    )


def sampson_distance(E: np.ndarray, ray_a: np.ndarray, ray_b: np.ndarray) -> np.ndarray:
    """Sampson distance (N,) of correspondences to ``x_b^T E x_a = 0``, in normalised
    image units (multiply by the focal length for pixels); rays (N, 3) with z = 1."""
    ex_a = ray_a @ E.T
    etx_b = ray_b @ E
    num = np.einsum("ij,ij->i", ray_b, ex_a) ** 2
    den = ex_a[:, 0] ** 2 + ex_a[:, 1] ** 2 + etx_b[:, 0] ** 2 + etx_b[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def triangulation_depths(
    ray_a: np.ndarray, ray_b: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depths of the closest points between rays of cameras ``a`` and ``b``.

    ``ray_a``, ``ray_b`` (N, 3) rays (z = 1) in each camera's frame, pose
    ``X_b = R X_a + t``. Returns ``(z_a, z_b, parallax)``: z-depths along each
    camera's axis (in units of ``|t|``; negative = behind) and the angle
    between the two rays in radians.
    """
    c = -R.T @ t  # centre of b in a's frame
    rb = ray_b @ R  # b's rays in a's frame (rows: R^T r)
    aa = np.einsum("ij,ij->i", ray_a, ray_a)
    bb = np.einsum("ij,ij->i", rb, rb)
    ab = np.einsum("ij,ij->i", ray_a, rb)
    ac = ray_a @ c
    bc = rb @ c
    det = ab * ab - aa * bb
    det = np.where(np.abs(det) < 1e-15, -1e-15, det)
    z_a = (ab * bc - bb * ac) / det
    z_b = (aa * bc - ab * ac) / det
    cos = ab / np.sqrt(aa * bb)
    parallax = np.arccos(np.clip(cos, -1.0, 1.0))
    return z_a, z_b, parallax


def choose_pose(
    E: np.ndarray, ray_a: np.ndarray, ray_b: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pose of ``E`` (of its four) with most rays in front of both cameras.

    Rays (N, 3) with z = 1 in each camera; rays closer to parallel than
    ``eps`` radians are not counted. Returns ``(R, t, front, parallax)`` with
    ``t`` unit, ``front`` (N,) bool and ``parallax`` (N,) radians for that pose.
    """
    R1, R2, t0 = cv2.decomposeEssentialMat(E)
    t0 = t0.ravel() / max(np.linalg.norm(t0), 1e-300)
    best: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    for R in (R1, R2):
        for t in (t0, -t0):
            z_a, z_b, par = triangulation_depths(ray_a, ray_b, R, t)
            front = (z_a > 0) & (z_b > 0)
            score = int((front & (par >= eps)).sum())
            if best is None or score > best[0]:
                best = (score, np.asarray(R, dtype=np.float64), t.copy(), front, par)
    assert best is not None
    return best[1], best[2], best[3], best[4]
