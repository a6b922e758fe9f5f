"""One image of the stream and the project frame it is placed in (metres, CRS minus origin)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from .camera import CameraModel


# --------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Attitude:
    """Yaw (heading, clockwise from north), pitch and roll in degrees."""

    yaw: float
    pitch: float
    roll: float


@dataclass(frozen=True)
class GnssFix:
    """A GNSS position: WGS84 latitude/longitude (degrees), altitude (metres).

    ``altitude`` is as recorded (EXIF: above sea level for most drones; the
    pipeline never assumes it is above ground). ``source`` is ``"exif"`` or
    ``"csv"``. ``yaw`` (degrees) is an optional heading from a GNSS CSV.
    """

    lat: float
    lon: float
    altitude: float | None
    source: str = "exif"
    yaw: float | None = None


@dataclass
class Frame:
    """One image of the stream with everything read from its file.

    ``index`` is the position in the stream (0-based). ``position`` is the GNSS
    fix in the local world frame (metres), filled in by the runner once the
    project's CRS is known; ``None`` without GNSS.

    ``width`` x ``height`` is the pixel grid the pipeline works in: the flight's
    reference size. A uniformly resized copy keeps its own size in ``file_size``
    (``None`` when the file has the reference size): its features, depth views and
    camera are in the reference grid, its GCP-list pixels and ``poses.json`` camera
    in the file's (:attr:`file_scale`). EXIF fields for the intrinsics:
    ``focal_plane_px_per_mm`` (FocalPlaneXResolution over its unit) is the
    sensor's pixel density for an image ``exif_size`` (PixelX/YDimension) large.
    """

    path: Path
    name: str
    width: int
    height: int
    capture_time: datetime | None = None
    make: str | None = None
    model: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    gnss: GnssFix | None = None
    relative_altitude: float | None = None
    gimbal: Attitude | None = None
    flight: Attitude | None = None
    focal_plane_px_per_mm: float | None = None
    exif_size: tuple[int, int] | None = None
    file_size: tuple[int, int] | None = None
    camera: CameraModel | None = None
    index: int = -1
    position: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def heading(self) -> float | None:
        """Best heading of the camera's top edge from metadata (degrees), if any."""
        if self.gimbal is not None:
            return self.gimbal.yaw
        if self.gnss is not None and self.gnss.yaw is not None:
            return self.gnss.yaw
        if self.flight is not None:
            return self.flight.yaw
        return None

    @property
    def pixel_size(self) -> tuple[int, int]:
        """The file's own size (pixels): ``file_size``, else ``width`` x ``height``."""
        return self.file_size or (self.width, self.height)

    @property
    def file_scale(self) -> tuple[float, float]:
        """(x, y) file pixels per working pixel, edge-aligned: ``u_file + 0.5 = (u + 0.5) * sx``."""
        fw, fh = self.pixel_size
        return fw / self.width, fh / self.height

    def summary(self) -> dict[str, Any]:
        """JSON-ready description (for logs and GeoJSON properties)."""
        return {
            "index": self.index,
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "file_size": list(self.file_size) if self.file_size else None,
            "camera_source": self.camera.source if self.camera else None,
            "capture_time": self.capture_time.isoformat() if self.capture_time else None,
            "make": self.make,
            "model": self.model,
            "focal_mm": self.focal_mm,
            "focal_35mm": self.focal_35mm,
            "lat": self.gnss.lat if self.gnss else None,
            "lon": self.gnss.lon if self.gnss else None,
            "altitude": self.gnss.altitude if self.gnss else None,
            "gnss_source": self.gnss.source if self.gnss else None,
            "relative_altitude": self.relative_altitude,
            "heading": self.heading,
        }


# --------------------------------------------------------------------------
# Project frame
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class LocalFrame:
    """The project's metric frame: a projected CRS and a local origin.

    World coordinates used inside the pipeline are ``crs_coords - origin``
    (metres). ``georeferenced`` is false for runs without GNSS, whose products
    are in an arbitrary local frame (``crs`` is then ``None``); ``metric`` says
    whether the scale is metric (GNSS, or a user flight height).
    """

    crs: str | None
    origin: np.ndarray
    georeferenced: bool = True
    metric: bool = True

    def to_crs(self, local: np.ndarray) -> np.ndarray:
        """Local world coordinates (N, 3) to CRS coordinates (float64)."""
        return np.asarray(local, dtype=float) + self.origin

    def to_local(self, crs_xyz: np.ndarray) -> np.ndarray:
        """CRS coordinates (N, 3) to local world coordinates."""
        return np.asarray(crs_xyz, dtype=float) - self.origin

    def to_dict(self) -> dict[str, Any]:
        return {
            "crs": self.crs,
            "origin": np.asarray(self.origin).tolist(),
            "georeferenced": self.georeferenced,
            "metric": self.metric,
        }
