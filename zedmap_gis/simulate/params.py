"""Every parameter of the flight simulator, with units, and their validation."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from ..errors import ZedmapError

#: Diagonal of a 35 mm film frame (mm), the reference of "35 mm equivalent" focal lengths.
DIAGONAL_35MM = math.hypot(36.0, 24.0)
#: Sensor width (mm, along the long side) of the EXIF model "SIMULATOR" in the sensor table.
SENSOR_WIDTH_MM = 6.17


@dataclass
class SimParams:
    """Parameters of a simulated flight (scene, camera, flight, GNSS, rendering).

    Lengths are metres, angles degrees, pixels in OpenCV's convention; the
    world is the projected CRS ``crs`` (easting, northing, up). Every field
    has a default, so ``SimParams()`` is the standard flight and
    ``SimParams(frames=12, width=1024, height=768)`` a small one.
    """

    # --- flight plan -------------------------------------------------------
    frames: int = 20
    """Number of frames in the flight (split over the strips, earlier strips get the extras)."""
    strips: int = 2
    """Number of parallel strips, flown as a serpentine (alternate strips fly back)."""
    altitude_m: float = 60.0
    """Planned camera height above the ground of the take-off point (m)."""
    forward_overlap: float = 0.8
    """Overlap between consecutive frames along a strip (fraction of the footprint, flat ground)."""
    side_overlap: float = 0.6
    """Overlap between neighbouring strips (fraction of the footprint, flat ground)."""
    heading_deg: float = 0.0
    """Heading of the first strip (degrees clockwise from grid north); later strips alternate."""
    frame_interval_s: float = 2.0
    """Time between consecutive frames of a strip (s)."""
    strip_turn_s: float = 8.0
    """Extra time for the turn between two strips (s)."""
    start_time: str = "2024-06-21T10:00:00"
    """Capture time of the first frame (ISO 8601, local camera time as DJI writes it)."""
    attitude_jitter_deg: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """One-sigma random deviation of the true (roll, pitch, yaw) from the plan (degrees)."""
    position_jitter_m: tuple[float, float] = (0.5, 0.3)
    """One-sigma (horizontal, vertical) deviation of the true camera centre from the plan (m)."""

    # --- GNSS and IMU reports ----------------------------------------------
    gnss: bool = True
    """Write GNSS (EXIF GPS block and gnss.csv); ``False`` simulates a flight without GNSS."""
    gnss_sigma_m: tuple[float, float] = (2.0, 3.0)
    """One-sigma GNSS noise, (horizontal per axis, vertical) in metres."""
    gnss_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant GNSS error (east, north, up) in metres added to every fix."""
    imu_sigma_deg: float = 0.2
    """One-sigma noise of the reported gimbal angles around the true attitude (degrees)."""

    # --- camera ------------------------------------------------------------
    width: int = 2000
    """Frame width (pixels)."""
    height: int = 1500
    """Frame height (pixels)."""
    focal_35mm: float = 24.0
    """Focal length in 35 mm terms (mm, diagonal definition: f_px = f35 * hypot(w, h) / 43.27)."""
    principal_offset_px: tuple[float, float] = (0.0, 0.0)
    """Principal point offset (pixels) from the image centre ((w - 1) / 2, (h - 1) / 2)."""
    distortion: tuple[float, float, float, float, float] = (-0.015, 0.004, 0.0, 0.0, 0.0)
    """Brown-Conrady distortion (k1, k2, p1, p2, k3) in OpenCV's model."""

    # --- image formation ---------------------------------------------------
    supersample: int = 1
    """Rays per pixel along each axis (1 = one ray per pixel; textures are mip-filtered)."""
    exposure_sigma_ev: float = 0.0
    """One-sigma per-frame exposure change (EV stops, 0 = constant exposure)."""
    motion_blur_px: float = 0.0
    """Length of the linear motion blur along the direction of flight (pixels, 0 = none)."""
    noise_sigma: float = 1.0
    """Sensor noise (one sigma, 8-bit digital numbers)."""
    jpeg_quality: int = 92
    """JPEG quality (1 to 100)."""
    sun_azimuth_deg: float = 135.0
    """Sun azimuth (degrees clockwise from north) for the Lambertian shading."""
    sun_elevation_deg: float = 50.0
    """Sun elevation above the horizon (degrees)."""

    # --- scene -------------------------------------------------------------
    crs: str = "EPSG:32633"
    """Projected CRS of the world (metres)."""
    center_lat: float = 47.07
    """WGS84 latitude of the scene centre (degrees)."""
    center_lon: float = 15.44
    """WGS84 longitude of the scene centre (degrees)."""
    base_elevation_m: float = 350.0
    """Mean terrain elevation above sea level (m)."""
    terrain_relief_m: float = 6.0
    """Peak-to-peak height of the rolling terrain (m)."""
    buildings_per_ha: float = 9.0
    """Building density (buildings per hectare of scene)."""
    building_height_m: tuple[float, float] | None = None
    """Range of building heights, ground to the top of the roof (m); ``None`` = 3 to 25 m,
    capped at 60 % of the altitude."""
    trees_per_ha: float = 40.0
    """Tree density in open ground (trees per hectare of scene)."""
    markers: int = 12
    """Number of ground-control markers (about half on flat roofs, the rest on the ground)."""
    marker_size_m: tuple[float, float] = (0.5, 1.0)
    """Range of the markers' side length (m)."""
    scene_resolution_m: float | None = None
    """Cell size of the height field, texture and truth rasters (m); ``None`` = GSD / 2."""
    margin_m: float = 6.0
    """Scene margin around the union of the frames' footprints (m)."""

    # --- outputs -----------------------------------------------------------
    seed: int = 0
    """Random seed: the same seed and parameters give byte-identical files."""
    name_prefix: str = "SIM_"
    """Frame file names are ``{name_prefix}{index + 1:04d}.JPG``."""
    write_depth: bool = True
    """Write the per-frame true depth maps (``truth/depth/*.npy``)."""
    write_truth_rasters: bool = True
    """Write the true DSM and ortho COGs (``truth/dsm.tif``, ``truth/ortho.tif``)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes copied into ``truth/poses.json``."""

    # ------------------------------------------------------------------------
    def validate(self) -> SimParams:
        """Check every value; raises :class:`ZedmapError` (one line) for a bad one."""

        def bad(msg: str) -> ZedmapError:
            return ZedmapError(f"simulate: {msg}")

        if self.frames < 1:
            raise bad(f"frames must be at least 1 (got {self.frames})")
        if self.strips < 1:
            raise bad(f"strips must be at least 1 (got {self.strips})")
        if self.strips > self.frames:
            raise bad(f"strips ({self.strips}) cannot exceed frames ({self.frames})")
        if not (5.0 <= self.altitude_m <= 500.0):
            raise bad(f"altitude must be between 5 and 500 m (got {self.altitude_m})")
        for name in ("forward_overlap", "side_overlap"):
            v = getattr(self, name)
            if not (0.0 <= v <= 0.95):
                raise bad(f"{name.replace('_', ' ')} must be between 0 and 0.95 (got {v})")
        if not (32 <= self.width <= 12000 and 32 <= self.height <= 12000):
            raise bad(f"frame size must be 32 to 12000 pixels a side (got {self.width}x{self.height})")
        if not (4.0 <= self.focal_35mm <= 300.0):
            raise bad(f"35 mm focal length must be between 4 and 300 mm (got {self.focal_35mm})")
        if len(self.attitude_jitter_deg) != 3 or any(
            not (0.0 <= a <= 10.0) for a in self.attitude_jitter_deg
        ):
            raise bad("attitude jitter must be three values (roll, pitch, yaw) from 0 to 10 degrees")
        if len(self.position_jitter_m) != 2 or any(v < 0 for v in self.position_jitter_m):
            raise bad("position jitter must be two non-negative values (horizontal, vertical) in m")
        if len(self.gnss_sigma_m) != 2 or any(v < 0 or v > 100 for v in self.gnss_sigma_m):
            raise bad("GNSS sigma must be two values (horizontal, vertical) from 0 to 100 m")
        if len(self.gnss_bias_m) != 3 or any(abs(v) > 1000 for v in self.gnss_bias_m):
            raise bad("GNSS bias must be three values (east, north, up) within +-1000 m")
        if not (0.0 <= self.imu_sigma_deg <= 10.0):
            raise bad(f"IMU sigma must be between 0 and 10 degrees (got {self.imu_sigma_deg})")
        if len(self.distortion) != 5 or any(abs(v) > 1.0 for v in self.distortion):
            raise bad("distortion must be five values (k1, k2, p1, p2, k3), each within +-1")
        if len(self.principal_offset_px) != 2:
            raise bad("principal point offset must be two values (pixels)")
        if abs(self.principal_offset_px[0]) > self.width / 4 or abs(
            self.principal_offset_px[1]
        ) > self.height / 4:
            raise bad("principal point offset must stay within a quarter of the frame")
        if self.supersample not in (1, 2, 3, 4):
            raise bad(f"supersample must be 1 to 4 (got {self.supersample})")
        if not (0.0 <= self.exposure_sigma_ev <= 3.0):
            raise bad(f"exposure sigma must be 0 to 3 EV (got {self.exposure_sigma_ev})")
        if not (0.0 <= self.motion_blur_px <= 50.0):
            raise bad(f"motion blur must be 0 to 50 pixels (got {self.motion_blur_px})")
        if not (0.0 <= self.noise_sigma <= 50.0):
            raise bad(f"noise sigma must be 0 to 50 (got {self.noise_sigma})")
        if not (1 <= self.jpeg_quality <= 100):
            raise bad(f"JPEG quality must be 1 to 100 (got {self.jpeg_quality})")
        if not (5.0 <= self.sun_elevation_deg <= 90.0):
            raise bad(f"sun elevation must be 5 to 90 degrees (got {self.sun_elevation_deg})")
        if self.frame_interval_s <= 0 or self.strip_turn_s < 0:
            raise bad("frame interval must be positive and the strip turn time non-negative")
        if not (-85.0 <= self.center_lat <= 85.0 and -180.0 <= self.center_lon <= 180.0):
            raise bad("scene centre latitude/longitude out of range")
        if not (-400.0 <= self.base_elevation_m <= 8000.0):
            raise bad(f"base elevation must be -400 to 8000 m (got {self.base_elevation_m})")
        if not (0.0 <= self.terrain_relief_m <= 100.0):
            raise bad(f"terrain relief must be 0 to 100 m (got {self.terrain_relief_m})")
        if self.building_height_m is not None:
            if len(self.building_height_m) != 2:
                raise bad("building heights must be a range (lowest, highest) in m")
            lo, hi = self.building_height_m
            if not (2.0 <= lo <= hi <= 100.0):
                raise bad("building heights must be a range within 2 to 100 m")
            if hi > 0.8 * self.altitude_m:
                raise bad(
                    f"buildings up to {hi:g} m need an altitude of at least {hi / 0.8:.0f} m"
                )
        if self.buildings_per_ha < 0 or self.trees_per_ha < 0 or self.markers < 0:
            raise bad("densities and the marker count must be non-negative")
        mlo, mhi = self.marker_size_m
        if not (0.1 <= mlo <= mhi <= 5.0):
            raise bad("marker sizes must be a range within 0.1 to 5 m")
        if self.scene_resolution_m is not None and not (0.002 <= self.scene_resolution_m <= 1.0):
            raise bad("scene resolution must be 0.002 to 1 m")
        if self.margin_m < 0:
            raise bad("margin must be non-negative")
        if not self.name_prefix or any(c in self.name_prefix for c in "/\\ \t"):
            raise bad("name prefix must be a non-empty file-name fragment")
        from datetime import datetime

        try:
            datetime.fromisoformat(self.start_time)
        except ValueError:
            raise bad(f"start time {self.start_time!r} is not ISO 8601") from None
        from ..georef.crs import resolve_crs

        try:
            resolve_crs(self.crs)
        except ZedmapError as exc:
            raise bad(str(exc)) from None
        return self

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy of every parameter."""
        return dataclasses.asdict(self)

    # Derived quantities ---------------------------------------------------
    @property
    def building_heights(self) -> tuple[float, float]:
        """The building height range in use (m)."""
        if self.building_height_m is not None:
            return (float(self.building_height_m[0]), float(self.building_height_m[1]))
        hi = min(25.0, 0.6 * self.altitude_m)
        return (min(3.0, hi), hi)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels from the 35 mm equivalent (diagonal definition)."""
        return self.focal_35mm / DIAGONAL_35MM * math.hypot(self.width, self.height)

    @property
    def gsd_m(self) -> float:
        """Ground sample distance at nadir on ground at the take-off elevation (m/pixel)."""
        return self.altitude_m / self.focal_px
