"""Cloud-to-cloud comparison of an estimated point cloud with a reference cloud.

Distances are metres, in the CRS both clouds share. For each point of a
deterministic subsample of the estimate (at most ``max_points``, drawn with a
fixed seed), the distance to its nearest reference point (scipy ``cKDTree``)
is measured; the result reports the median, NMAD (1.4826 * median(|d -
median(d)|)), mean, RMSE and quantiles of those distances over the points
where the reference has data (a reference point within ``overlap_radius``,
1 m, horizontally), and the same over all points.

The vertical offset is the median of ``z_est - z_ref`` where ``z_ref`` is the
height of the reference point nearest *in the horizontal plane* (within
``xy_radius``, default three times the reference's mean point spacing):
nearest neighbours in 3D would shrink a vertical offset towards zero.

Alignment (optional, same words as for DSMs): ``vertical`` removes that
median vertical offset, ``xyz`` estimates a 3D translation by robust
point-to-plane ICP (translation only, Huber weights; reference normals from 12 neighbours).
The offset is reported as estimate minus reference, next to the aligned
distance statistics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ZedmapError
from .alignment import ALIGN_MODES
from .statistics import NMAD_FACTOR, nmad


def subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """Indices of at most ``max_points`` points, the same for the same input (sorted)."""
    n = len(points)
    if n <= max_points:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def distance_stats(d: np.ndarray) -> dict[str, float]:
    """Median, NMAD, mean, RMSE and quantiles of distances (metres)."""
    d = np.asarray(d, dtype=float)
    if d.size == 0:
        nan = float("nan")
        return {"n": 0, "median": nan, "nmad": nan, "mean": nan, "rmse": nan, "p95": nan, "max": nan}
    return {
        "n": int(d.size),
        "median": float(np.median(d)),
        "nmad": nmad(d),
        "mean": float(d.mean()),
        "rmse": float(np.sqrt(np.mean(d * d))),
        "p95": float(np.quantile(d, 0.95)),
        "max": float(d.max()),
    }


def mean_spacing(points: np.ndarray, sample: int = 5000, seed: int = 0, tree: cKDTree | None = None) -> float:
    """Median distance to the nearest other point (metres), on a subsample."""
    if len(points) < 2:
        return float("nan")
    tree = tree if tree is not None else cKDTree(points)
    idx = subsample(points, sample, seed)
    d, _ = tree.query(points[idx], k=2)
    return float(np.median(d[:, 1]))


def _vertical_offsets(est: np.ndarray, ref: np.ndarray, tree_xy: cKDTree, radius: float) -> np.ndarray:
    d, j = tree_xy.query(est[:, :2], k=1, distance_upper_bound=radius)
    ok = np.isfinite(d)
    return est[ok, 2] - ref[j[ok], 2]


def _icp_translation(
    est: np.ndarray, ref: np.ndarray, tree: cKDTree, t0: np.ndarray, iterations: int = 40, k_normal: int = 12
) -> tuple[np.ndarray, int]:
    """Translation t minimising Huber-weighted point-to-plane distances of est + t to ref.

    Reference normals (PCA of ``k_normal`` neighbours) are computed once per matched point.
    """
    t = t0.copy()
    n_normal = min(k_normal, len(ref))
    normals_ref = np.full((len(ref), 3), np.nan)
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007
        q = est + t
        _, j = tree.query(q, k=1)
        todo = np.unique(j[np.isnan(normals_ref[j, 0])])
        if todo.size:
            _, nb = tree.query(ref[todo], k=n_normal)
            P = ref[nb] - ref[nb].mean(axis=1, keepdims=True)
            _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", P, P))
            normals_ref[todo] = vec[:, :, 0]
        normals = normals_ref[j]
        r = np.einsum("ni,ni->n", q - ref[j], normals)
        s = NMAD_FACTOR * np.median(np.abs(r - np.median(r))) + 1e-9
        w = np.clip(2.5 * s / np.maximum(np.abs(r), 1e-12), 0.0, 1.0)  # Huber weights
        w[np.abs(r) > 5 * s] = 0.0
        A = (normals * w[:, None]).T @ normals
        b = -(normals * w[:, None]).T @ r
        try:
            step = np.linalg.solve(A + 1e-9 * np.eye(3), b)
        except np.linalg.LinAlgError:
            break
        t = t + step
        if np.linalg.norm(step) < 1e-3:  # 1 mm
            break
    return t, it


def cloud_to_cloud(
    estimate: np.ndarray,
    reference: np.ndarray,
    align: str = "none",
    max_points: int = 100_000,
    max_reference: int = 5_000_000,
    seed: int = 0,
    xy_radius: float | None = None,
    overlap_radius: float = 1.0,
    icp_points: int = 20_000,
    icp_reference: int = 300_000,
) -> dict[str, Any]:
    """Nearest-neighbour distances from ``estimate`` (N, 3) to ``reference`` (M, 3), metres.

    Distances are summarised over the *overlap*: estimate points with a
    reference point within ``overlap_radius`` metres horizontally (parts of
    the estimate the reference does not cover are counted in
    ``overlap_fraction``, not measured). Returns ``raw``
    and, with alignment, ``aligned`` distance statistics (see
    :func:`distance_stats`), ``vertical_offset`` (median z_est - z_ref of
    horizontal nearest neighbours within ``xy_radius``), ``offset`` (dx, dy,
    dz: estimate minus reference, removed by the alignment) and the counts.
    The ICP of ``xyz`` runs on at most ``icp_points`` overlap points against
    at most ``icp_reference`` reference points (deterministic subsamples).
    """
    if align not in ALIGN_MODES:
        raise ZedmapError(f"alignment must be one of {', '.join(ALIGN_MODES)}, not {align!r}")
    est = np.asarray(estimate, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    if est.ndim != 2 or est.shape[1] != 3 or len(est) == 0:
        raise ZedmapError("the estimated cloud has no points")
    if ref.ndim != 2 or ref.shape[1] != 3 or len(ref) == 0:
        raise ZedmapError("the reference cloud has no points")
    n_est_total = len(est)
    ref = ref[subsample(ref, max_reference, seed + 1)]
    est = est[subsample(est, max_points, seed)]
    # Work relative to a common origin for precision (UTM coordinates are large).
    origin = np.floor(np.median(ref, axis=0))
    est = est - origin
    ref = ref - origin
    tree = cKDTree(ref)
    tree_xy = cKDTree(ref[:, :2])
    spacing = mean_spacing(ref, seed=seed, tree=tree)
    radius = float(xy_radius) if xy_radius is not None else 3.0 * spacing if math.isfinite(spacing) else 1.0

    def overlap(points: np.ndarray) -> np.ndarray:
        d, _ = tree_xy.query(points[:, :2], k=1, distance_upper_bound=overlap_radius)
        return np.isfinite(d)

    inside = overlap(est)
    if not inside.any():
        raise ZedmapError(f"the clouds do not overlap (no reference point within {overlap_radius:g} m "
                          "horizontally of the estimate)")
    d_in, _ = tree.query(est[inside], k=1)
    dz = _vertical_offsets(est[inside], ref, tree_xy, radius)
    out: dict[str, Any] = {
        "align": align,
        "n_estimate": int(n_est_total),
        "n_estimate_used": int(len(est)),
        "n_reference_used": int(len(ref)),
        "n_overlap": int(inside.sum()),
        "overlap_fraction": float(inside.mean()),
        "overlap_radius": float(overlap_radius),
        "reference_spacing": spacing,
        "xy_radius": radius,
        "raw": distance_stats(d_in),
        "vertical_offset": float(np.median(dz)) if dz.size else float("nan"),
        "vertical_offset_mean": float(np.mean(dz)) if dz.size else float("nan"),
        "vertical_offset_nmad": nmad(dz),
        "n_vertical": int(dz.size),
        "offset_convention": "estimate minus reference (m); aligned = estimate moved by -offset",
    }
    if align == "none":
        out["offset"] = {"dx": 0.0, "dy": 0.0, "dz": 0.0}
        return out
    t = np.array([0.0, 0.0, -out["vertical_offset"] if dz.size else 0.0])
    if align == "xyz":
        sel = np.nonzero(inside)[0]
        sel = sel[:: max(1, int(math.ceil(len(sel) / icp_points)))]
        ref_icp = ref[subsample(ref, icp_reference, seed + 2)]
        t, it = _icp_translation(est[sel], ref_icp, cKDTree(ref_icp), t)
        out["icp_iterations"] = it
        out["icp_points"] = int(len(sel))
    moved = est + t
    inside_al = overlap(moved)
    d_al, _ = tree.query(moved[inside_al], k=1)
    out["offset"] = {"dx": float(-t[0]), "dy": float(-t[1]), "dz": float(-t[2])}
    out["aligned"] = distance_stats(d_al)
    out["n_overlap_aligned"] = int(inside_al.sum())
    return out


__all__ = ["cloud_to_cloud", "distance_stats", "mean_spacing", "subsample"]
