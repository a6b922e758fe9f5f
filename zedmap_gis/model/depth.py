"""Depth requests and dense depth maps (metres along the optical axis, pixels of the frame)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera import CameraModel, Pose
from .window import Anchors


# --------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------
@dataclass
class View:
    """An image with its camera and pose, at processing resolution."""

    frame: int
    image: np.ndarray  # (H, W, 3) uint8 RGB
    camera: CameraModel
    pose: Pose


@dataclass
class DepthRequest:
    """Input of a depth model for one cluster.

    ``reference`` is the middle frame, ``neighbours`` its BA neighbours (for
    multi-view backends), all resized to ``camera.width`` (the processing
    width). ``anchors`` are scaled to that resolution. ``device`` is
    ``"cpu"`` or ``"cuda"``; ``seed`` makes stochastic backends repeatable.

    ``min_views``: a multi-view backend may leave unknown (NaN) what fewer
    than this many neighbours confirm, when at least that many neighbours
    were usable. The core asks for 2 when every neighbour comes before the
    reference in the stream (a live window): what only one of them sees
    (mostly the leading part of the image) two partners of a later frame see
    again. Single-view backends ignore it.
    """

    cluster: int
    reference: View
    neighbours: list[View]
    anchors: Anchors
    device: str = "cpu"
    seed: int = 0
    min_views: int = 1


@dataclass
class DepthMap:
    """Dense metric z-depth of one frame.

    ``depth`` (H, W) float32 metres along the optical axis, NaN where unknown;
    ``confidence`` (H, W) float32 in [0, 1]; ``camera`` the intrinsics at this
    resolution (distortion as in the frame: depth pixels are in the frame's own,
    distorted, pixel grid); ``pose`` the frame's pose; ``image`` (H, W, 3) uint8
    RGB at the same resolution, for colouring fused products.
    """

    frame: int
    depth: np.ndarray
    confidence: np.ndarray
    camera: CameraModel
    pose: Pose
    image: np.ndarray | None = None
    cluster: int = -1
    backend: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def valid_fraction(self) -> float:
        return float(np.isfinite(self.depth).mean())
