"""Features computed once per frame and shared by every window that contains it."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..config import MatchingConfig
from ..frames import load_gray, load_rgb
from ..model import Features, Frame
from ..stages import Matcher


@dataclass
class _Entry:
    lock: threading.Lock = field(default_factory=threading.Lock)
    features: Features | None = None
    scale: tuple[float, float] = (0.0, 0.0)


class FeatureStore:
    """Computes a frame's features on first use and keeps them until :meth:`drop`.

    ``get(frame)`` loads the frame's grey image at the matching resolution
    (``round(frame.width * params.downsample)`` pixels wide, with
    :func:`zedmap_gis.frames.load_gray`'s decoding), runs
    ``matcher.extract`` once and caches the result under ``frame.index``.
    Keypoints are in full-resolution pixels of the frame. The store is
    thread-safe: concurrent ``get`` calls for one frame extract once (the
    others wait), different frames extract in parallel.

    The exact scales between the full-resolution and the matching-resolution
    pixel grids come from :func:`decode_scales`; they can differ slightly
    between the axes (rounded image sizes). The matcher gets the horizontal
    one, and the store corrects the keypoints' ``v`` for the vertical one, so
    that keypoints are exact full-resolution pixels and :meth:`scale_of`
    (horizontal) and :meth:`scales_of` (both axes) describe the mapping
    ``u_match = (u_full + 0.5) * s - 0.5``.

    With ``colors=True`` the colour image is decoded instead of the grey one
    (the grey image is derived from it exactly as ``load_gray`` does) and
    ``Features.colors`` is filled with each keypoint's RGB at the matching
    resolution when the matcher left it empty.

    Long flights: call :meth:`drop` (or :meth:`drop_before`) for frames no
    longer part of any window; memory is then bounded by the frames kept.
    ``extract_calls`` counts the extractions done, ``timings`` holds the
    ``load_s`` / ``extract_s`` seconds of each cached frame.
    """

    def __init__(self, matcher: Matcher, params: MatchingConfig, colors: bool = True) -> None:
        self.matcher = matcher
        self.params = params
        self.colors = colors
        self.extract_calls = 0
        self.timings: dict[int, dict[str, float]] = {}
        self._entries: dict[int, _Entry] = {}
        self._lock = threading.Lock()
        self._pool: Any = None

    # ------------------------------------------------------------------
    def prefetch(self, frame: Frame) -> None:
        """Start computing ``frame``'s features in a background thread (one worker).

        Frames are prefetched as they arrive, so extraction overlaps bundle
        adjustment and depth estimation of earlier clusters; :meth:`get`
        waits for a prefetch in progress instead of extracting twice.
        """
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="zedmap-features")
        self._pool.submit(self._prefetch, frame)

    def _prefetch(self, frame: Frame) -> None:
        try:
            self.get(frame)
        except Exception:  # reported when a window asks for the frame
            with self._lock:
                self._entries.pop(frame.index, None)

    def close(self) -> None:
        """Stop the prefetch thread (pending prefetches are dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def matching_width(self, frame: Frame) -> int:
        """Width in pixels of the matching-resolution image of ``frame``: ``downsample`` of
        the frame, at least ``min_width`` (or the frame's width, if smaller) and at most
        ``max_width`` pixels when those are set."""
        w = max(1, round(frame.width * self.params.downsample))
        floor = int(self.params.min_width or 0)
        if floor > 0:
            w = max(w, min(floor, frame.width))
        cap = int(self.params.max_width or 0)
        return min(w, cap) if cap > 0 else w

    def get(self, frame: Frame, max_width: int | None = None) -> Features:
        """Features of ``frame`` (keypoints in full-resolution pixels), computed once.

        ``max_width`` (pixels, optional) caps the matching width for this frame when
        its features are computed now (a frame that only needs a PnP pose can be
        matched at a lower resolution); features already in the store are returned
        as they are, whatever their width (:meth:`scale_of` gives it)."""
        if frame.index < 0:
            raise ValueError(f"frame {frame.name} has no stream index (frame.index = -1)")
        with self._lock:
            entry = self._entries.get(frame.index)
            if entry is None:
                entry = self._entries[frame.index] = _Entry()
        with entry.lock:
            if entry.features is None:
                entry.features, entry.scale = self._compute(frame, max_width)
            return entry.features

    def _compute(self, frame: Frame, max_width: int | None = None) -> tuple[Features, tuple[float, float]]:
        t0 = time.perf_counter()
        width = self.matching_width(frame)
        if max_width is not None and max_width > 0:
            width = min(width, int(max_width))
        if self.colors:
            rgb = load_rgb(frame.path, width=width)
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        else:
            rgb = None
            gray = load_gray(frame.path, width=width)
        h, w = gray.shape[:2]
        if (w >= h) != (frame.width >= frame.height) and w != h:
            raise ValueError(
                f"{frame.name}: decoded image is {w}x{h} but the frame is "
                f"{frame.width}x{frame.height} (rotated by EXIF orientation?)"
            )
        sx, sy = decode_scales(frame, (h, w), width)
        t1 = time.perf_counter()
        feats = self.matcher.extract(frame.index, gray, sx)
        t2 = time.perf_counter()
        with self._lock:
            self.extract_calls += 1
        feats.frame = frame.index
        kp = np.asarray(feats.keypoints, dtype=np.float64).reshape(-1, 2)
        if sy != sx and len(kp):
            kp = kp.copy()
            kp[:, 1] = (kp[:, 1] + 0.5) * (sx / sy) - 0.5
        feats.keypoints = kp
        if rgb is not None and feats.colors is None:
            feats.colors = sample_colors(rgb, kp, sx, sy)
        with self._lock:
            self.timings[frame.index] = {"load_s": t1 - t0, "extract_s": t2 - t1}
        return feats, (sx, sy)

    # ------------------------------------------------------------------
    def scales_of(self, index: int) -> tuple[float, float]:
        """(horizontal, vertical) scale, matching-resolution / full-resolution pixels,
        of frame ``index`` (its features must be in the store)."""
        with self._lock:
            entry = self._entries.get(index)
        if entry is None or entry.features is None:
            raise KeyError(f"frame {index} has no features in the store")
        return entry.scale

    def scale_of(self, index: int) -> float:
        """Horizontal scale (matching / full-resolution pixels) of frame ``index``: the
        ``scale`` handed to ``matcher.extract``."""
        return self.scales_of(index)[0]

    def drop(self, index: int) -> None:
        """Forget the features of frame ``index`` (no error if absent)."""
        with self._lock:
            self._entries.pop(index, None)
            self.timings.pop(index, None)

    def drop_before(self, index: int) -> list[int]:
        """Forget every frame with a stream index below ``index``; returns those dropped."""
        with self._lock:
            old = sorted(i for i in self._entries if i < index)
        for i in old:
            self.drop(i)
        return old

    def keep_only(self, indices: Iterable[int]) -> list[int]:
        """Forget every frame not in ``indices``; returns those dropped."""
        wanted = set(indices)
        with self._lock:
            old = sorted(i for i in self._entries if i not in wanted)
        for i in old:
            self.drop(i)
        return old

    def cached(self) -> list[int]:
        """Stream indices of the frames whose features are held, sorted."""
        with self._lock:
            return sorted(i for i, e in self._entries.items() if e.features is not None)

    def __contains__(self, index: object) -> bool:
        with self._lock:
            entry = self._entries.get(index)  # type: ignore[call-overload]
        return entry is not None and entry.features is not None

    def __len__(self) -> int:
        return len(self.cached())


def sample_colors(rgb: np.ndarray, uv_full: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """RGB (N, 3) uint8 of ``rgb`` (matching resolution, scales ``sx``, ``sy``) at the
    full-resolution pixels ``uv_full`` (N, 2), nearest pixel."""
    h, w = rgb.shape[:2]
    u = np.clip(np.rint((uv_full[:, 0] + 0.5) * sx - 0.5), 0, w - 1).astype(np.intp)
    v = np.clip(np.rint((uv_full[:, 1] + 0.5) * sy - 0.5), 0, h - 1).astype(np.intp)
    return np.ascontiguousarray(rgb[v, u], dtype=np.uint8)


def decode_scales(frame: Frame, shape: tuple[int, int], width: int) -> tuple[float, float]:
    """Exact (sx, sy) with ``u_match = (u_full + 0.5) * sx - 0.5`` (same for v, sy) for the
    image of ``shape`` (h, w) that :func:`zedmap_gis.frames.load_rgb` returned for
    ``frame`` at ``width``.

    ``load_rgb`` decodes JPEGs with libjpeg's DCT scaling by the largest
    factor ``f`` in (8, 4, 2) with ``frame.width // f >= width`` that divides both
    sides of the frame (an image of
    ``ceil(W / f)`` x ``ceil(H / f)`` pixels, exactly ``1 / f`` of the frame),
    then resizes it, centre-aligned, to the target: the scales are
    ``w / (f * ceil(W / f))`` and ``h / (f * ceil(H / f))``, which is not
    ``h / H`` when ``H`` is not a multiple of ``f`` (2250-pixel-high frames at
    a quarter: 563 rows of exactly 4 pixels, not 562.5). Other images are
    resized directly: ``w / W`` and ``h / H``. Kept in step with ``load_rgb``
    by a test (``tests/test_matching.py``).
    """
    h, w = shape
    factor = 1
    if Path(frame.path).suffix.lower() in (".jpg", ".jpeg"):
        for f in (8, 4, 2):
            if frame.width // f >= width and frame.width % f == 0 and frame.height % f == 0:
                factor = f
                break
    rw = -(-frame.width // factor)
    rh = -(-frame.height // factor)
    return w / (factor * rw), h / (factor * rh)
