"""Cameras and poses: intrinsics with Brown distortion (pixels, OpenCV convention) and
world-to-camera rotations ``R`` with centres ``C`` (metres)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry import distort_normalized, undistort_normalized


# --------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with Brown-Conrady distortion (OpenCV's five terms).

    ``fx, fy, cx, cy`` are in pixels of an image ``width`` x ``height``; the
    distortion terms act on normalised coordinates as in OpenCV.
    ``source`` says where the intrinsics came from (``"file"``, ``"exif-35mm"``,
    ``"exif-sensor-table"``, ``"simulator"``, ...); ``guessed`` is true when they
    were derived from EXIF rather than calibrated.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    source: str = "file"
    guessed: bool = False

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (pixels)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=float
        )

    @property
    def dist(self) -> np.ndarray:
        """Distortion vector in OpenCV order (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def scaled(self, scale: float) -> CameraModel:
        """The same camera for the image resized by ``scale`` (pixel-centre convention)."""
        w = max(1, int(round(self.width * scale)))
        h = max(1, int(round(self.height * scale)))
        sx, sy = w / self.width, h / self.height
        return dataclasses.replace(
            self,
            width=w,
            height=h,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def scaled_to_width(self, width: int) -> CameraModel:
        """The same camera resized so that the image is ``width`` pixels wide."""
        return self.scaled(width / self.width)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) to distorted pixel coordinates (N, 2)."""
        p = np.asarray(points_cam, dtype=float)
        xn = p[:, :2] / p[:, 2:3]
        if self.has_distortion:
            xn = distort_normalized(xn, self.k1, self.k2, self.p1, self.p2, self.k3)
        return np.column_stack([self.fx * xn[:, 0] + self.cx, self.fy * xn[:, 1] + self.cy])

    def border_pixels(self, per_side: int = 8) -> np.ndarray:
        """The image border (4 * ``per_side``, 2) pixels, clockwise from the top-left corner."""
        w, h = self.width - 1.0, self.height - 1.0
        t = np.linspace(0.0, 1.0, per_side, endpoint=False)
        return np.concatenate([
            np.column_stack([t * w, np.zeros_like(t)]),
            np.column_stack([np.full_like(t, w), t * h]),
            np.column_stack([w - t * w, np.full_like(t, h)]),
            np.column_stack([np.zeros_like(t), h - t * h]),
        ])

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to undistorted normalised rays (N, 3) with z = 1.

        Many points (whole images) are undistorted by OpenCV's iterative
        ``undistortImagePoints`` (about 10x faster; round trip better than 1e-5 px),
        few by the pure-numpy fixed-point iteration.
        """
        uv = np.asarray(uv, dtype=float)
        if self.has_distortion and len(uv) >= 2000:
            import cv2

            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-14)
            p = cv2.undistortImagePoints(uv.reshape(-1, 1, 2), self.K, self.dist, crit).reshape(-1, 2)
            xu = np.column_stack([(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy])
        else:
            xd = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
            xu = undistort_normalized(xd, self.k1, self.k2, self.p1, self.p2, self.k3)
        return np.column_stack([xu, np.ones(len(xu))])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraModel:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def pixel_ray_grid(camera: CameraModel) -> np.ndarray:
    """Undistorted rays (H, W, 3), z = 1, of every pixel centre of ``camera`` (read-only, float32).

    The ray of pixel (u, v) is ``out[v, u]`` in the camera frame (undistorted
    with :meth:`CameraModel.pixel_rays`). Memoised by the camera's geometry
    (size, intrinsics and distortion, not its ``source``; 16 cameras,
    about 10 MB each at 1024 x 768): the stereo backend builds it for a depth
    map's camera, and the products' visibility filter and ortho ask again for
    the same camera (every tile, every view)."""
    return _ray_grid((camera.width, camera.height, float(camera.fx), float(camera.fy), float(camera.cx),
                      float(camera.cy), float(camera.k1), float(camera.k2), float(camera.p1), float(camera.p2),
                      float(camera.k3)))


@functools.lru_cache(maxsize=16)
def _ray_grid(geometry: tuple[Any, ...]) -> np.ndarray:
    camera = CameraModel(*geometry)
    h, w = camera.height, camera.width
    uv = np.empty((h, w, 2))
    uv[..., 0] = np.arange(w)[None, :]
    uv[..., 1] = np.arange(h)[:, None]
    rays = np.empty((h, w, 3), np.float32)
    rays[..., :2] = camera.pixel_rays(uv.reshape(-1, 2))[:, :2].reshape(h, w, 2)
    rays[..., 2] = 1.0
    rays.setflags(write=False)
    return rays


@dataclass(frozen=True)
class Pose:
    """Camera pose: world-to-camera rotation ``R`` (3x3) and centre ``C`` (3,), metres."""

    R: np.ndarray
    C: np.ndarray

    @property
    def t(self) -> np.ndarray:
        """World-to-camera translation ``-R C``."""
        return -self.R @ self.C

    @property
    def optical_axis(self) -> np.ndarray:
        """Unit viewing direction in the world frame."""
        return self.R[2].copy()

    def to_dict(self) -> dict[str, Any]:
        return {"R": np.asarray(self.R).tolist(), "C": np.asarray(self.C).tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pose:
        return cls(R=np.asarray(d["R"], dtype=float), C=np.asarray(d["C"], dtype=float))
