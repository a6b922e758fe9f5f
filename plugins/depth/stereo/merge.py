"""Merging the pairs' depth maps and checking them against the anchors.

All maps are in the reference frame's own (distorted) pixel grid at
processing width; depths are z-depths in metres along its optical axis and
disparities the rectified disparities of each pair (pixels), which set the
expected precision of each depth: ``sigma_z / z = sigma_d / d``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from zedmap_gis.metrics.statistics import NMAD_FACTOR

from .anchors import CleanAnchors


def sample_at(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of ``image`` (H, W) at the nearest pixels of ``uv`` (N, 2); NaN outside."""
    h, w = image.shape[:2]
    u = np.round(uv[:, 0]).astype(int)
    v = np.round(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(len(uv), np.nan, dtype=np.float64)
    out[ok] = image[v[ok], u[ok]]
    return out


def closest_in_window(image: np.ndarray, uv: np.ndarray, reference: np.ndarray, radius: int) -> np.ndarray:
    """Per point of ``uv`` (N, 2): the value of ``image`` within ``radius`` pixels
    (square window around the nearest pixel) closest to ``reference`` (N,); NaN
    when the window holds no finite value."""
    h, w = image.shape[:2]
    u = np.round(uv[:, 0]).astype(int)
    v = np.round(uv[:, 1]).astype(int)
    offs = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offs, offs)
    uu = np.clip(u[:, None] + du.ravel()[None], 0, w - 1)
    vv = np.clip(v[:, None] + dv.ravel()[None], 0, h - 1)
    vals = image[vv, uu].astype(np.float64)  # (N, K)
    diff = np.abs(vals - reference[:, None])
    diff[~np.isfinite(diff)] = np.inf
    best = np.argmin(diff, axis=1)
    out = vals[np.arange(len(uv)), best]
    out[~np.isfinite(diff[np.arange(len(uv)), best])] = np.nan
    return out


@dataclass
class PairScale:
    """Scale applied to one pair's depths from its anchor ratios (1 = none)."""

    scale: float
    median_ratio: float
    n_anchors: int
    applied: bool

    def to_dict(self) -> dict[str, float | int | bool]:
        return {"scale": round(self.scale, 6), "median_ratio": round(self.median_ratio, 6),
                "n_anchors": self.n_anchors, "applied": self.applied}


def pair_scale(
    depth: np.ndarray,
    anchors: CleanAnchors,
    min_anchors: int = 30,
    min_change: float = 0.002,
    k_se: float = 3.0,
) -> PairScale:
    """Robust scale ``median(z_anchor / z_stereo)`` of one pair (metres / metres).

    It is applied only with at least ``min_anchors`` anchors on the pair's
    valid pixels and when it differs from 1 by more than ``min_change`` and
    by more than ``k_se`` robust standard errors: a consistent offset between
    the pair's baseline and the BA's metric scale.
    """
    if len(anchors) == 0:
        return PairScale(1.0, float("nan"), 0, False)
    zs = sample_at(depth, anchors.uv)
    ok = np.isfinite(zs) & (zs > 0)
    n = int(ok.sum())
    if n < min_anchors:
        return PairScale(1.0, float("nan"), n, False)
    ratio = anchors.depth[ok] / zs[ok]
    med = float(np.median(ratio))
    mad = float(np.median(np.abs(ratio - med))) * NMAD_FACTOR
    se = 1.2533 * mad / np.sqrt(n)
    apply = abs(med - 1.0) > max(min_change, k_se * se)
    return PairScale(med if apply else 1.0, med, n, bool(apply))


@dataclass
class MergeResult:
    """Merged depth (H, W) float32 metres (NaN unknown), the number of pairs that
    agree at each pixel (0 = none), the relative precision ``sigma_z / z``
    expected from the disparities, and counts."""

    depth: np.ndarray
    n_agree: np.ndarray
    rel_sigma: np.ndarray
    stats: dict[str, float] = field(default_factory=dict)


def _result(z: np.ndarray, n_agree: np.ndarray, rel_sigma: np.ndarray, conflict: np.ndarray) -> MergeResult:
    """Conflicting pixels dropped (NaN, ``n_agree`` 0) and the merge's pixel shares."""
    n_agree[conflict] = 0
    bad = n_agree == 0
    z[bad] = np.nan
    rel_sigma[bad] = np.nan
    total = z.size
    stats = {
        "multi_pair": float((n_agree >= 2).sum() / total),
        "single_pair": float((n_agree == 1).sum() / total),
        "conflict": float(conflict.sum() / total),
    }
    return MergeResult(z.astype(np.float32), n_agree, rel_sigma.astype(np.float32), stats)


def merge_pairs(
    depths: list[np.ndarray],
    disps: list[np.ndarray],
    sigma_disp: float = 0.3,
    k_sigma: float = 3.0,
    rel_tol: float = 0.01,
) -> MergeResult:
    """Per pixel: the pairs that agree with their median within ``rel_tol`` (fraction)
    or ``k_sigma`` expected sigmas, averaged with inverse-variance weights
    (``sigma_z / z = sigma_disp / d``, ``sigma_disp`` in pixels).

    A pixel seen by several pairs that do not agree is rejected (NaN); a
    pixel seen by one pair keeps that pair's depth (``n_agree`` 1).
    """
    if len(depths) == 2:
        return _merge_two(depths, disps, sigma_disp, k_sigma, rel_tol)
    Z = np.stack(depths).astype(np.float32)  # (P, H, W)
    D = np.stack(disps).astype(np.float32)
    finite = np.isfinite(Z) & (D > 0)
    n_valid = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.float32(sigma_disp) / D  # sigma_z / z per pair
        if len(depths) == 1:
            agree = finite
        else:
            # Only pixels with a finite depth (no all-NaN slices: no warning, and
            # warnings.catch_warnings is not thread-safe with depth maps in threads).
            seen = finite.any(axis=0)
            med = np.full(Z.shape[1:], np.nan, np.float32)
            med[seen] = np.nanmedian(np.where(finite, Z, np.nan)[:, seen], axis=0)
            dev = np.abs(Z - med[None]) / med[None]
            tol = np.maximum(np.float32(rel_tol), np.float32(k_sigma) * rel)
            agree = finite & ((dev <= tol) | (n_valid == 1)[None])
        w = np.where(agree, 1.0 / np.maximum(rel, 1e-6) ** 2, 0.0).astype(np.float32)
        wsum = w.sum(axis=0)
        z = (np.where(agree, Z, 0.0) * w).sum(axis=0) / wsum
        rel_sigma = 1.0 / np.sqrt(wsum)
    n_agree = agree.sum(axis=0).astype(np.int8)
    conflict = (n_valid >= 2) & (n_agree < 2)
    return _result(z, n_agree, rel_sigma, conflict)


def _merge_two(
    depths: list[np.ndarray], disps: list[np.ndarray], sigma_disp: float, k_sigma: float, rel_tol: float,
) -> MergeResult:
    """:func:`merge_pairs` for exactly two pairs (the usual case), with fewer temporaries."""
    z0, z1 = (np.asarray(z, dtype=np.float32) for z in depths)
    d0, d1 = (np.asarray(d, dtype=np.float32) for d in disps)
    f0 = np.isfinite(z0) & (d0 > 0)
    f1 = np.isfinite(z1) & (d1 > 0)
    both = f0 & f1
    s = np.float32(sigma_disp)
    with np.errstate(invalid="ignore", divide="ignore"):
        w0 = np.where(f0, d0 * d0, 0.0).astype(np.float32)  # inverse relative variance * sigma^2
        w1 = np.where(f1, d1 * d1, 0.0).astype(np.float32)
        # Agreement: |z0 - z1| / mean within rel_tol or k sigma of the difference.
        diff = np.abs(z0 - z1) * 2.0 / (z0 + z1)
        tol = np.maximum(np.float32(rel_tol), np.float32(k_sigma) * s * np.sqrt(1.0 / w0 + 1.0 / w1))
        conflict = both & ~(diff <= tol)
        wsum = w0 + w1
        z = (np.where(f0, z0, 0.0) * w0 + np.where(f1, z1, 0.0) * w1) / wsum
        rel_sigma = s / np.sqrt(wsum)
    n_agree = (f0.astype(np.int8) + f1.astype(np.int8))
    return _result(z, n_agree, rel_sigma, conflict)


@dataclass
class AnchorCheck:
    """Outcome of :func:`check_against_anchors`: ``depth`` with the rejected pixels
    set to NaN, ``rejected`` (H, W) bool, ``residual`` (N,) relative anchor
    residual ``(z_stereo - z_anchor) / z_anchor`` (NaN where the stereo depth is
    unknown), ``bad`` (N,) bool anchors beyond the tolerance."""

    depth: np.ndarray
    rejected: np.ndarray
    residual: np.ndarray
    bad: np.ndarray

    def stats(self) -> dict[str, float | int]:
        r = self.residual[np.isfinite(self.residual)]
        return {
            "anchors_on_stereo": int(r.size),
            "median_rel_diff": float(np.median(np.abs(r))) if r.size else float("nan"),
            "bad_anchors": int(self.bad.sum()),
            "rejected_fraction": float(self.rejected.mean()),
        }


def anchor_tolerance(anchors: CleanAnchors, rel_tol: float, sigma_k: float) -> np.ndarray:
    """Per anchor (N,): the relative depth difference it tolerates, ``rel_tol`` (fraction)
    or ``sigma_k`` of its own relative sigma, whichever is larger."""
    return np.maximum(rel_tol, sigma_k * anchors.sigma / anchors.depth) if len(anchors) else np.zeros(0)


def _nearest_anchors(anchors: CleanAnchors, nodes: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` anchors nearest to each node (M, 2) pixels within ``radius`` pixels:
    ``near`` (M, k) bool and ``idx`` (M, k) anchor indices (0 where not near)."""
    kk = min(k, len(anchors))
    dist, idx = cKDTree(anchors.uv).query(nodes, k=kk, distance_upper_bound=radius)
    near = np.isfinite(dist).reshape(len(nodes), kk)
    return near, np.where(near, idx.reshape(len(nodes), kk), 0)


def check_against_anchors(
    depth: np.ndarray,
    anchors: CleanAnchors,
    rel_tol: float = 0.02,
    sigma_k: float = 3.0,
    radius: float = 24.0,
    k: int = 8,
    step: int = 4,
    edge_px: int = 2,
) -> AnchorCheck:
    """Reject stereo regions that the anchors contradict.

    Each anchor is compared with the stereo depths within ``edge_px`` pixels
    of its pixel; it disagrees when none of them is within ``rel_tol``
    (fraction) or ``sigma_k`` of its own relative sigma. On a grid of ``step`` pixels, a node is suspicious when,
    among its ``k`` nearest anchors within ``radius`` pixels, at least two
    disagree and they outnumber those that agree. A stereo pixel of a
    suspicious node is rejected when its depth agrees (same tolerance) with
    none of those anchors. Isolated wrong anchors (already rare after
    screening) cannot reject anything on their own.
    """
    h, w = depth.shape
    n = len(anchors)
    zs = sample_at(depth, anchors.uv) if n else np.zeros(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        resid = (zs - anchors.depth) / anchors.depth if n else np.zeros(0)
    tol = anchor_tolerance(anchors, rel_tol, sigma_k)
    # An anchor on a depth edge may sit a pixel off its surface: it disagrees only
    # when no stereo depth within ``edge_px`` pixels matches it.
    zw = closest_in_window(depth, anchors.uv, anchors.depth, edge_px) if n else np.zeros(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        resid_w = (zw - anchors.depth) / anchors.depth if n else np.zeros(0)
    bad = np.isfinite(resid_w) & (np.abs(resid_w) > tol)
    good = np.isfinite(resid_w) & ~bad
    rejected = np.zeros((h, w), dtype=bool)
    if bad.sum() < 2:
        return AnchorCheck(depth, rejected, resid, bad)
    gv, gu = np.mgrid[step // 2:h:step, step // 2:w:step]
    nodes = np.column_stack([gu.ravel(), gv.ravel()]).astype(float)
    # Only nodes with two disagreeing anchors within the radius can be suspicious.
    n_bad_near = cKDTree(anchors.uv[bad]).query_ball_point(nodes, radius, return_length=True)
    cand = np.flatnonzero(n_bad_near >= 2)
    if len(cand) == 0:
        return AnchorCheck(depth, rejected, resid, bad)
    near_c, idx_c = _nearest_anchors(anchors, nodes[cand], k, radius)
    n_bad = (near_c & bad[idx_c]).sum(axis=1)
    n_good = (near_c & good[idx_c]).sum(axis=1)
    sus = (n_bad >= 2) & (n_bad > n_good)
    if not sus.any():
        return AnchorCheck(depth, rejected, resid, bad)
    # Per suspicious node: its nearby anchors (row j of near / idx_safe).
    near, idx_safe = near_c[sus], idx_c[sus]
    node_of = np.full(gv.shape, -1, dtype=np.int64)
    node_of.ravel()[cand[sus]] = np.arange(int(sus.sum()))
    block = np.repeat(np.repeat(node_of, step, axis=0), step, axis=1)[:h, :w]
    full = np.full((h, w), -1, dtype=np.int64)
    full[: block.shape[0], : block.shape[1]] = block
    pv, pu = np.nonzero((full >= 0) & np.isfinite(depth))
    nid = full[pv, pu]
    za = anchors.depth[idx_safe[nid]]  # (M, k)
    ta = tol[idx_safe[nid]]
    z = depth[pv, pu][:, None]
    agree_any = (near[nid] & (np.abs(z - za) <= ta * za)).any(axis=1)
    rej = ~agree_any
    rejected[pv[rej], pu[rej]] = True
    out = depth.copy()
    out[rejected] = np.nan
    return AnchorCheck(out, rejected, resid, bad)


def anchor_confirmed(
    depth: np.ndarray,
    mask: np.ndarray,
    anchors: CleanAnchors,
    rel_tol: float = 0.02,
    sigma_k: float = 3.0,
    radius: float = 24.0,
    k: int = 8,
    step: int = 4,
) -> np.ndarray:
    """Pixels of ``mask`` (H, W) bool whose depth (metres) agrees with at least one of
    the ``k`` anchors nearest to them within ``radius`` pixels: within ``rel_tol``
    (fraction) or ``sigma_k`` of the anchor's own relative sigma, as in
    :func:`check_against_anchors`. The neighbours are looked up once per node of a
    ``step``-pixel grid. A sparse tie point of the bundle adjustment that agrees is
    a second opinion on a depth that one stereo pair alone has seen.
    """
    out = np.zeros(depth.shape, dtype=bool)
    pv, pu = np.nonzero(mask & np.isfinite(depth))
    if len(anchors) == 0 or len(pv) == 0:
        return out
    ncols = depth.shape[1] // step + 1
    uniq, inverse = np.unique((pv // step) * ncols + pu // step, return_inverse=True)
    nodes = np.column_stack([(uniq % ncols) * step + step / 2.0, (uniq // ncols) * step + step / 2.0])
    near, idx = _nearest_anchors(anchors, nodes, k, radius)
    near, idx = near[inverse], idx[inverse]  # (M, k) per masked pixel
    za, ta = anchors.depth[idx], anchor_tolerance(anchors, rel_tol, sigma_k)[idx]
    z = depth[pv, pu][:, None]
    agree = (near & (np.abs(z - za) <= ta * za)).any(axis=1)
    out[pv[agree], pu[agree]] = True
    return out
