"""``sift``: OpenCV SIFT keypoints spread over a grid, RootSIFT L2 mutual-ratio matching.

Extraction works on the downsampled grey copy (matching resolution) and
returns keypoints in full-resolution pixels. SIFT detects with a low
``contrast_threshold`` (its cost hardly depends on it); the grid's per-cell
fair share then keeps the strongest keypoints of each cell, so that a cell of
weak texture is effectively detected at a lower threshold than a busy one
(see :mod:`zedmap_plugins.matchers.spread`). Descriptors are computed only
for the kept keypoints and stored as RootSIFT (L1-normalised, square-rooted:
L2 distance between them is the Hellinger distance between SIFT histograms).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.model import Features
from zedmap_gis.stages import Implementation, MatcherParams

from .common import coerce_params, keypoint_arrays
from .nn import mutual_ratio_match
from .spread import select_spread, to_full_resolution


@dataclass
class SiftParams(MatcherParams):
    """SIFT matcher parameters (on top of :class:`~zedmap_gis.stages.MatcherParams`).

    ``contrast_threshold`` OpenCV's DoG contrast threshold (low on purpose:
    the grid quota picks the strongest per cell); ``edge_threshold`` the
    edge-response limit; ``octave_layers`` and ``sigma`` the scale space;
    ``root_sift`` stores RootSIFT descriptors (else plain SIFT, L2-normalised).
    See ``docs/tuning.md#matcher-sift-orb``.
    """

    contrast_threshold: float = 0.01
    edge_threshold: float = 10.0
    octave_layers: int = 3
    sigma: float = 1.6
    root_sift: bool = True


def root_sift(desc: np.ndarray) -> np.ndarray:
    """SIFT descriptors (N, 128) to RootSIFT (unit L2 norm), float32."""
    d = np.asarray(desc, dtype=np.float32)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d, dtype=np.float32)


class SiftMatcher:
    """SIFT features spread over the frame; mutual nearest neighbours in L2 distance."""

    def __init__(self, params: MatcherParams | None = None, context: Any = None) -> None:
        self.params: SiftParams = coerce_params(params, SiftParams)

    def _sift(self) -> tuple[cv2.SIFT, float]:
        """A SIFT detector and the offset (pixels) to add to its keypoints.

        OpenCV's SIFT doubles the image first, with a plain resize that shifts
        every keypoint by +0.25 pixel from the pixel-centre convention; the
        offset removes it (checked by mirroring an image). OpenCV's
        ``enable_precise_upscale`` avoids the shift too, but its smoother
        doubling gives fewer matches (``docs/tuning.md#matcher-sift-orb``).
        """
        p = self.params
        sift = cv2.SIFT_create(
            nfeatures=0,
            nOctaveLayers=int(p.octave_layers),
            contrastThreshold=float(p.contrast_threshold),
            edgeThreshold=float(p.edge_threshold),
            sigma=float(p.sigma),
        )
        return sift, -0.25

    def extract(self, frame: int, gray: np.ndarray, scale: float) -> Features:
        """Features of one frame.

        ``gray`` (h, w) uint8 is the frame downsampled by ``scale`` (matching
        resolution). Returned ``keypoints`` are full-resolution pixels,
        ``(u + 0.5) / scale - 0.5``; ``scales`` the SIFT keypoint diameter in
        full-resolution pixels; ``descriptors`` (N, 128) float32 (RootSIFT by
        default), ``binary=False``.
        """
        p = self.params
        gray = np.ascontiguousarray(gray, dtype=np.uint8)
        h, w = gray.shape[:2]
        sift, offset = self._sift()
        kps = sift.detect(gray, None)
        uv, resp, _ = keypoint_arrays(kps)
        keep = select_spread(uv, resp, w, h, p.grid, p.max_features)
        chosen = [kps[i] for i in keep]
        desc = None
        if chosen:
            chosen, desc = sift.compute(gray, chosen)
        if not chosen or desc is None:
            return Features(
                frame=frame,
                keypoints=np.zeros((0, 2)),
                descriptors=np.zeros((0, 128), dtype=np.float32),
                scales=np.zeros(0),
            )
        uv, _, size = keypoint_arrays(chosen)
        uv = uv + offset
        if p.root_sift:
            desc = root_sift(desc)
        else:
            desc = np.asarray(desc, dtype=np.float32)
            desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return Features(
            frame=frame,
            keypoints=to_full_resolution(uv, scale),
            descriptors=np.ascontiguousarray(desc, dtype=np.float32),
            scales=size / scale,
            binary=False,
        )

    def match(self, a: Features, b: Features) -> np.ndarray:
        """(K, 2) int index pairs into ``a`` and ``b``: mutual nearest neighbours in
        L2 distance passing the ratio test ``params.ratio``."""
        return mutual_ratio_match(a.descriptors, b.descriptors, self.params.ratio, binary=False)


@hookimpl
def zedmap_gis_matchers() -> list[Implementation]:
    return [
        Implementation(
            name="sift",
            stage="matcher",
            factory=SiftMatcher,
            params=SiftParams,
            summary=(
                "OpenCV SIFT (RootSIFT descriptors), grid-spread; L2 mutual nearest "
                "neighbours with ratio test (slower than orb, more robust on vegetation)."
            ),
        )
    ]
