"""From a metric depth on the reference grid to a :class:`~zedmap_gis.model.DepthMap`.

Confidence in [0, 1] is the product of two terms:

* the anchor agreement: the fraction of anchors whose depth the result
  reproduces within the fit threshold (metres), one number for the map;
* the ensemble agreement per pixel: ``1 / (1 + (spread / tau)^2)`` where
  ``spread`` is the robust spread of the ensemble members (1.4826 x MAD,
  metres) and ``tau`` the expected depth error: the largest of the median
  anchor sigma, the robust spread of the anchor residuals, and 0.1 % of the
  median anchor depth. With a single ensemble member this term is 1.

Depth is NaN where it is not finite or not positive, and where the
confidence is below ``min_confidence``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from zedmap_gis.metrics.statistics import NMAD_FACTOR
from zedmap_gis.model import DepthMap, DepthRequest

from .anchors import AnchorSet
from .fit import auto_threshold, sample_bilinear


def robust_spread(members: np.ndarray) -> np.ndarray | None:
    """1.4826 x median absolute deviation over axis 0 of (E, H, W); None for E < 2."""
    if members.shape[0] < 2:
        return None
    med = np.median(members, axis=0)
    return NMAD_FACTOR * np.median(np.abs(members - med[None]), axis=0)


def make_depth_map(
    request: DepthRequest,
    depth: np.ndarray,
    spread: np.ndarray | None,
    anchors: AnchorSet,
    *,
    backend: str,
    fit_threshold: float = 0.0,
    min_confidence: float = 0.0,
    info: dict[str, Any] | None = None,
) -> DepthMap:
    """Assemble the DepthMap; adds residual and confidence statistics to ``info``."""
    ref = request.reference
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)

    at = sample_bilinear(np.where(valid, depth, np.nan), anchors.uv)
    res = at - anchors.z
    finite = np.isfinite(res)
    thr = fit_threshold if fit_threshold > 0 else auto_threshold(anchors.z, anchors.sigma)
    inlier_ratio = float(np.mean(np.abs(res[finite]) <= thr)) if finite.any() else 0.0
    if finite.any():
        r = res[finite]
        mad = NMAD_FACTOR * float(np.median(np.abs(r - np.median(r))))
    else:
        mad = 0.0
    tau = max(float(np.median(anchors.sigma)), mad, 1e-3 * float(np.median(anchors.z)), 1e-9)

    conf = np.full(depth.shape, inlier_ratio, dtype=np.float64)
    if spread is not None:
        conf = conf / (1.0 + (np.asarray(spread, dtype=np.float64) / tau) ** 2)
    conf = np.where(valid, np.clip(np.nan_to_num(conf, nan=0.0), 0.0, 1.0), 0.0)
    if min_confidence > 0:
        valid &= conf >= min_confidence
    out = np.where(valid, depth, np.nan).astype(np.float32)
    conf = np.where(valid, conf, 0.0).astype(np.float32)

    info = dict(info or {})
    info.update(
        {
            "status": "ok",
            "anchor_residual_after_m": float(np.median(np.abs(res[finite]))) if finite.any() else float("nan"),
            "anchor_inlier_ratio": inlier_ratio,
            "anchor_threshold_m": thr,
            "expected_error_m": tau,
            "valid_fraction": float(valid.mean()),
            "median_confidence": float(np.median(conf)),
        }
    )
    return DepthMap(
        frame=ref.frame,
        depth=out,
        confidence=conf,
        camera=ref.camera,
        pose=ref.pose,
        image=ref.image,
        cluster=request.cluster,
        backend=backend,
        info=info,
    )
