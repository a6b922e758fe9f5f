"""``stereo``: anchor-guided semi-global matching of the middle frame against its BA neighbours.

For each neighbour: rectify (:mod:`.rectify`), search the disparity range
the anchors allow (:mod:`.range`), match with SGM and a left-right check
(:mod:`.sgm`) and bring the disparity back to z-depth in the reference
frame's own distorted pixel grid. The pairs are merged with a consistency
test (depths fewer pairs confirm than the request's ``min_views`` are
dropped) and checked against the anchors (:mod:`.merge`); holes with anchor
support are filled edge-aware (:mod:`.fill`).

Output: :class:`zedmap_gis.model.DepthMap` at exactly the reference image's
size (processing width), z-depth in metres along the optical axis (NaN =
unknown), confidence in [0, 1]: two agreeing pairs up to 1, one pair up to
``single_pair_confidence`` (both reduced where the disparity is small, i.e.
the depth imprecise, but never below ``fill_confidence + 0.05``); filled
pixels get ``fill_confidence / 2`` to ``fill_confidence`` with their anchor
support, so a pixel was filled exactly when ``0 < confidence <= fill_confidence``;
0 where the depth is NaN.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np

from zedmap_gis.model import CameraModel, DepthMap, DepthRequest, View, pixel_ray_grid

from .anchors import CleanAnchors, screen_anchors
from .fill import fill_holes
from .merge import anchor_confirmed, check_against_anchors, merge_pairs, pair_scale, sample_at
from .params import StereoParams
from .range import DisparityRange, coarse_range, range_from_anchors
from .rectify import PairGeometry, build_grids, pair_geometry, to_reference
from .sgm import SGMSettings, match_pair, refine_subpixel


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return np.ascontiguousarray(image, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def local_std(gray: np.ndarray, window: int) -> np.ndarray:
    """Grey-level standard deviation (H, W) over ``window`` x ``window`` pixels (8-bit levels)."""
    g = gray.astype(np.float32)
    m = cv2.blur(g, (window, window))
    m2 = cv2.blur(g * g, (window, window))
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def depth_edges(depth: np.ndarray, step: float, radius: int) -> np.ndarray:
    """Pixels (H, W) bool within ``radius`` pixels of a depth edge: a 3 x 3 window
    whose known depths span more than ``step`` (fraction of the nearest)."""
    kernel = np.ones((3, 3), np.uint8)
    known = np.isfinite(depth)
    zmin = cv2.erode(np.where(known, depth, np.inf).astype(np.float32), kernel)
    zmax = cv2.dilate(np.where(known, depth, -np.inf).astype(np.float32), kernel)
    with np.errstate(invalid="ignore", over="ignore"):
        edge = ((zmax - zmin) > step * zmin).astype(np.uint8)
    if radius > 0:
        edge = cv2.dilate(edge, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    return edge > 0


class StereoDepth:
    """The ``stereo`` depth model (see the module docstring); ``params`` is a
    :class:`StereoParams`, ``context`` the runner's stage context (optional)."""

    def __init__(self, params: StereoParams | None = None, context: Any = None) -> None:
        self.params = params if params is not None else StereoParams()
        self.context = context
        p = self.params
        self.sgm = SGMSettings(
            block_size=p.block_size, p1=p.p1, p2=p.p2, uniqueness=p.uniqueness,
            speckle_window=p.speckle_window, speckle_range=p.speckle_range,
            lr_max_diff=p.lr_max_diff, mode=p.sgm_mode, border_margin=p.border_margin,
        )

    # ------------------------------------------------------------------
    def rays(self, camera: CameraModel) -> np.ndarray:
        """Undistorted normalised coordinates (H, W, 2) of every pixel of ``camera``: the ray of
        pixel (u, v) is ``(x, y, 1)`` with ``(x, y) = out[v, u]`` (a read-only view of the
        core's memoised :func:`~zedmap_gis.model.pixel_ray_grid`, which the products reuse)."""
        return pixel_ray_grid(camera)[..., :2]

    def _range(
        self, anchors: CleanAnchors, geom: PairGeometry, ref: View, nb: View, ref_gray: np.ndarray,
        nb_gray: np.ndarray,
    ) -> DisparityRange | None:
        p = self.params
        rng = None
        if len(anchors) >= p.min_anchors:
            rng = range_from_anchors(anchors, geom, sigma_k=p.range_sigma, margin_near=p.range_margin_near,
                                     margin_far=p.range_margin_far, margin_px=p.range_margin_px,
                                     min_anchors=p.min_anchors)
        if rng is not None:
            return rng
        # Too few anchors: a coarse full-range search (depth from 2 baselines to far away).
        max_disp = geom.f / 2.0
        pair = build_grids(ref, nb, geom, (0.0, max_disp), self.rays(ref.camera), ref_gray, nb_gray)
        if pair is None:
            return None
        lr = coarse_range(pair.left, pair.right, max_disp)
        if lr is None:
            return None
        return DisparityRange(lr[0], lr[1], "coarse", 0, np.zeros(0), np.zeros(0))

    def _pair(
        self, ref: View, nb: View, anchors: CleanAnchors, rays: np.ndarray, ref_gray: np.ndarray,
        med_depth: float,
    ) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, Any]]:
        """Depth (H, W) metres and disparity (H, W) pixels of one pair in the reference grid,
        or ``None`` for both when the pair is skipped (the reason is in the info)."""
        p = self.params
        info: dict[str, Any] = {"frame": nb.frame}
        t = time.perf_counter()
        if nb.image.shape[:2] != (nb.camera.height, nb.camera.width):
            nb = View(nb.frame, nb.image, nb.camera.scaled(nb.image.shape[1] / nb.camera.width), nb.pose)
        try:
            geom = pair_geometry(ref, nb)
        except ValueError as exc:
            info["skipped"] = str(exc)
            return None, None, info
        info["baseline_m"] = round(geom.baseline, 4)
        info["quarter_turns"] = geom.quarter_turns
        if np.isfinite(med_depth):
            ratio = geom.baseline / med_depth
            info["base_ratio"] = round(ratio, 4)
            if not (p.min_base_ratio <= ratio <= p.max_base_ratio):
                info["skipped"] = f"baseline/depth {ratio:.3f} outside [{p.min_base_ratio}, {p.max_base_ratio}]"
                return None, None, info
        nb_gray = _gray(nb.image)
        rng = self._range(anchors, geom, ref, nb, ref_gray, nb_gray)
        if rng is None:
            info["skipped"] = "no disparity range (no anchors, no coarse match)"
            return None, None, info
        info["disparity_range"] = rng.to_dict()
        pair = build_grids(ref, nb, geom, (rng.lo, rng.hi), rays, ref_gray, nb_gray)
        if pair is None:
            info["skipped"] = "the images do not overlap"
            return None, None, info
        info["rectified_size"] = list(pair.size)
        info["num_disparities"] = pair.num_disp
        info["coverage"] = round(pair.coverage, 4)
        t_rect = time.perf_counter()
        info["t_rectify"] = t_rect - t
        disp = match_pair(pair, self.sgm)
        if p.subpixel_window > 0:
            disp = refine_subpixel(pair, disp, window=p.subpixel_window)
        t_sgm = time.perf_counter()
        info["t_sgm"] = t_sgm - t_rect
        depth_k, disp_k = to_reference(pair, disp)
        if p.pair_rescale:
            sc = pair_scale(depth_k, anchors)
            info["scale"] = sc.to_dict()
            if sc.applied:
                depth_k *= np.float32(sc.scale)
        info["valid"] = round(float(np.isfinite(depth_k).mean()), 4)
        info["t_back"] = time.perf_counter() - t_sgm
        return depth_k, disp_k, info

    # ------------------------------------------------------------------
    def predict(self, request: DepthRequest) -> DepthMap:
        """Dense z-depth of the request's reference frame (see the module docstring)."""
        p = self.params
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        if p.threads > 0:
            cv2.setNumThreads(int(p.threads))
        ref = request.reference
        cam = ref.camera
        h, w = ref.image.shape[:2]
        if (cam.width, cam.height) != (w, h):
            cam = cam.scaled(w / cam.width)
            ref = View(ref.frame, ref.image, cam, ref.pose)
        t = time.perf_counter()
        ref_gray = _gray(ref.image)
        rays = self.rays(cam)
        anchors = screen_anchors(request.anchors, cam, k=p.screen_k, min_agree=p.screen_agree,
                                 rel_tol=p.screen_tol)
        timings["prepare"] = time.perf_counter() - t
        med_depth = float(np.median(anchors.depth)) if len(anchors) else float("nan")

        def run_pair(nb: View) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, Any]]:
            return self._pair(ref, nb, anchors, rays, ref_gray, med_depth)

        workers = min(len(request.neighbours), os.cpu_count() or 1) if p.parallel_pairs else 1
        t = time.perf_counter()
        if workers > 1:
            # OpenCV's full SGBM runs on one core: the pairs run side by side (cv2 releases the GIL).
            with ThreadPoolExecutor(max_workers=workers) as pool:
                outcomes = list(pool.map(run_pair, request.neighbours))
        else:
            outcomes = [run_pair(nb) for nb in request.neighbours]
        timings["pairs_wall"] = time.perf_counter() - t
        depths = [d for d, _, _ in outcomes if d is not None]
        disps = [d for _, d, _ in outcomes if d is not None]
        pairs_info = [i for _, _, i in outcomes]
        timings["rectify"] = sum(i.get("t_rectify", 0.0) for i in pairs_info)
        timings["sgm"] = sum(i.get("t_sgm", 0.0) for i in pairs_info)
        timings["to_reference"] = sum(i.get("t_back", 0.0) for i in pairs_info)

        t = time.perf_counter()
        px = w / 1024.0  # radii are given for a 1024-pixel processing width
        if depths:
            merged = merge_pairs(depths, disps, sigma_disp=p.sigma_disp, rel_tol=p.merge_tol)
            depth, n_agree, rel_sigma, merge_stats = merged.depth, merged.n_agree, merged.rel_sigma, merged.stats
        else:
            depth = np.full((h, w), np.nan, np.float32)
            n_agree = np.zeros((h, w), np.int8)
            rel_sigma = np.full((h, w), np.nan, np.float32)
            merge_stats = {}
        unconfirmed = np.zeros((h, w), dtype=bool)
        if request.min_views > 1 and len(depths) >= request.min_views:
            # The core marks what fewer views confirm as not needed (see DepthRequest.min_views);
            # an anchor (a BA tie point) that agrees counts as a confirmation.
            unconfirmed = np.isfinite(depth) & (n_agree < request.min_views)
            unconfirmed &= ~anchor_confirmed(depth, unconfirmed, anchors, rel_tol=p.check_tol,
                                             sigma_k=p.check_sigma, radius=p.confirm_radius * px)
            depth = np.where(unconfirmed, np.float32(np.nan), depth)
            merge_stats["unconfirmed_dropped"] = float(unconfirmed.mean())
        if p.edge_guard > 0 and depths:
            # Foreground fattening at depth edges survives SGM's left-right check; a pixel
            # seen by one pair only has no second opinion: drop it near a depth edge.
            edge = depth_edges(depth, p.edge_step, int(round(p.edge_guard * px)))
            drop = edge & (n_agree == 1)
            depth = np.where(drop, np.float32(np.nan), depth)
            merge_stats["edge_dropped"] = float(drop.mean())
        untextured = np.zeros((h, w), dtype=bool)
        if p.texture_min > 0:
            # SGM fills uniform areas (water, flat roofs) with smooth but arbitrary disparities.
            untextured = local_std(ref_gray, p.texture_window) < p.texture_min
            if p.texture_single_only:
                untextured &= n_agree < 2
            depth = np.where(untextured, np.float32(np.nan), depth)
        check = check_against_anchors(depth, anchors, rel_tol=p.check_tol, sigma_k=p.check_sigma,
                                      radius=p.check_radius * px)
        depth = check.depth
        timings["merge"] = time.perf_counter() - t

        # Confidence of the stereo pixels: agreement of the pairs and their precision.
        stereo = np.isfinite(depth)
        with np.errstate(invalid="ignore"):
            precision = np.exp(-np.nan_to_num(rel_sigma, nan=1.0) / 0.01).astype(np.float32)
        base = np.where(n_agree >= 2, 1.0, p.single_pair_confidence).astype(np.float32)
        # Stereo pixels always rank above filled ones: filled <=> 0 < confidence <= fill_confidence.
        floor = min(1.0, p.fill_confidence + 0.05)
        confidence = np.where(stereo, np.maximum(base * precision, floor), 0.0).astype(np.float32)

        t = time.perf_counter()
        filled = np.zeros((h, w), dtype=bool)
        fill_support = np.zeros((h, w), dtype=np.int32)
        if (~stereo).any() and len(anchors) >= p.fill_min_anchors:
            fr = fill_holes(depth, confidence, anchors, ref.image, radius=p.fill_radius * px,
                            min_anchors=p.fill_min_anchors, sigma_s=p.fill_sigma_s * px,
                            sigma_r=p.fill_sigma_r, scale=p.fill_scale, max_rel_std=p.fill_max_std)
            depth, filled, fill_support = fr.depth, fr.filled, fr.support
            support_frac = np.clip(fill_support / (2.0 * p.fill_min_anchors), 0.0, 1.0)
            confidence[filled] = (p.fill_confidence * (0.5 + 0.5 * support_frac[filled])).astype(np.float32)
            if unconfirmed.any():  # not needed, so not filled either (filling them was worse)
                depth = np.where(unconfirmed, np.float32(np.nan), depth)
                filled &= ~unconfirmed
        timings["fill"] = time.perf_counter() - t

        depth = depth.astype(np.float32)
        depth[~(depth > 0)] = np.nan
        confidence[~np.isfinite(depth)] = 0.0
        confidence = np.clip(confidence, 0.0, 1.0).astype(np.float32)
        timings["total"] = time.perf_counter() - t_start

        final_at = sample_at(depth, anchors.uv) if len(anchors) else np.zeros(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rel_all = np.abs(final_at - anchors.depth) / anchors.depth if len(anchors) else np.zeros(0)
        rel_all = rel_all[np.isfinite(rel_all)]
        check_stats = check.stats()
        info = {
            "timings": {k: round(v, 4) for k, v in timings.items()},
            "valid_fraction": float(np.isfinite(depth).mean()),
            "stereo_fraction": float(stereo.mean()),
            "filled_fraction": float(filled.mean()),
            "untextured_fraction": float(untextured.mean()),
            "anchor_agreement": check_stats["median_rel_diff"],
            "anchor_agreement_final": float(np.median(rel_all)) if rel_all.size else float("nan"),
            "anchors": {"input": anchors.n_input, "outside": anchors.n_outside,
                        "isolated": anchors.n_isolated, "used": len(anchors)},
            "anchor_check": check_stats,
            "merge": merge_stats,
            "pairs": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in i.items()} for i in pairs_info],
            "min_views": request.min_views,
            "fill_radius_px": p.fill_radius * px,
            "fill_min_anchors": p.fill_min_anchors,
        }
        return DepthMap(
            frame=ref.frame, depth=depth, confidence=confidence, camera=cam, pose=ref.pose,
            image=ref.image, cluster=request.cluster, backend="stereo", info=info,
        )
