"""Clusters, features and what bundle adjustment of a cluster window gives (model frame, metres)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera import CameraModel, Pose


# --------------------------------------------------------------------------
# Clusters and bundle adjustment
# --------------------------------------------------------------------------
@dataclass
class Cluster:
    """A closed cluster of consecutive frames and its bundle-adjustment window.

    ``frames`` are stream indices in order; ``window`` is the BA window
    (the middle frame ``frames[len // 2]`` and its two neighbours, fewer for
    clusters of one or two frames); ``middle`` is the frame that gets a depth
    map. ``footprints`` holds the ground polygons (shapely, world metres)
    used to decide the cluster, keyed by frame index; ``reason`` says why the
    cluster closed (``"overlap"``, ``"turn"``, ``"triple"``, ``"max_frames"``, ``"end"``, or
    ``"pause"`` when a live stream paused; a merged strip tail gives ``"overlap+turn"`` etc.).
    """

    id: int
    frames: list[int]
    window: list[int]
    middle: int
    reason: str = "overlap"
    footprints: dict[int, Any] = field(default_factory=dict)
    overlaps: dict[int, float] = field(default_factory=dict)


@dataclass
class Features:
    """Keypoints and descriptors of one frame.

    ``keypoints`` are (N, 2) pixel coordinates in the *full-resolution*
    frame (distorted, as observed), ``descriptors`` (N, D), ``scales`` the
    keypoint size in full-resolution pixels, ``colors`` (N, 3) uint8 RGB.
    """

    frame: int
    keypoints: np.ndarray
    descriptors: np.ndarray
    scales: np.ndarray
    colors: np.ndarray | None = None
    binary: bool = False


@dataclass
class Anchors:
    """Sparse metric guidance for the depth model in one frame.

    ``uv`` (N, 2) pixels in the frame's full-resolution image, ``depth`` (N,)
    z-depth in metres along the optical axis, ``sigma`` (N,) one-sigma depth
    uncertainty in metres, ``points`` (N, 3) the world points (local frame).
    """

    frame: int
    uv: np.ndarray
    depth: np.ndarray
    sigma: np.ndarray
    points: np.ndarray

    def __len__(self) -> int:
        return len(self.depth)

    def scaled(self, scale: float) -> Anchors:
        """Anchors for the image resized by ``scale`` (depth unchanged)."""
        return dataclasses.replace(self, uv=(self.uv + 0.5) * scale - 0.5)

    def sparse_map(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Rasterise to (depth, sigma) maps of ``height`` x ``width``, NaN elsewhere.

        When two anchors fall in one pixel the more certain one wins.
        """
        depth = np.full((height, width), np.nan, dtype=np.float32)
        sigma = np.full((height, width), np.nan, dtype=np.float32)
        if len(self) == 0:
            return depth, sigma
        u = np.round(self.uv[:, 0]).astype(int)
        v = np.round(self.uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        order = np.argsort(-self.sigma[ok])  # least certain first, overwritten later
        uu, vv = u[ok][order], v[ok][order]
        depth[vv, uu] = self.depth[ok][order]
        sigma[vv, uu] = self.sigma[ok][order]
        return depth, sigma


@dataclass
class BAStats:
    """Statistics of one bundle-adjustment window (pixels, seconds)."""

    backend: str
    converged: bool
    iterations: int = 0
    rmse_initial: float = float("nan")
    rmse_final: float = float("nan")
    n_points: int = 0
    n_observations: int = 0
    seconds: float = 0.0
    status: str = "ok"
    message: str = ""
    rejected: str = ""  # why a first solution was rejected (the window was then solved again)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class WindowResult:
    """Outcome of a cluster's bundle adjustment.

    ``poses`` maps frame index to its pose (world frame) for every frame of
    the window; ``localized`` the poses of the cluster's other frames, found by
    PnP on the window's tie-points (not bundle-adjusted); ``fixed`` lists the pose anchors that were held fixed;
    ``points`` (N, 3) the triangulated tie-points; ``anchors`` the sparse depth
    of the middle frame, ``frame_anchors`` that of every posed frame of the
    cluster (the middle's included); ``fallback`` is true when the window
    failed and the poses come from GNSS/metadata alone; ``segment`` numbers the
    stretch of the pose chain the window belongs to (a flight without GNSS
    starts a new one where the chain breaks: segments are then unrelated until
    ground control ties them).
    """

    cluster: int
    poses: dict[int, Pose]
    stats: BAStats
    points: np.ndarray
    point_colors: np.ndarray | None = None
    residuals: np.ndarray | None = None
    anchors: Anchors | None = None
    fixed: list[int] = field(default_factory=list)
    fallback: bool = False
    camera: CameraModel | None = None
    localized: dict[int, Pose] = field(default_factory=dict)
    frame_anchors: dict[int, Anchors] = field(default_factory=dict)
    segment: int = 0
