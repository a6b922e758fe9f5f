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
#: The platforms a flight can be flown with.
PLATFORMS = ("multirotor", "fixed-wing")
#: EXIF styles: "dji" (a drone camera: 35 mm focal length, DJI XMP with gimbal angles),
#: "compact" (a compact camera on a fixed-wing: focal length in mm and focal-plane resolution only).
EXIF_STYLES = ("auto", "dji", "compact")
#: Largest off-nadir angle (degrees) the detailed scene of a fixed-wing flight covers by default.
FIXED_WING_VIEW_LIMIT_DEG = 45.0
#: The fixed-wing flight's defaults (see :meth:`SimParams.fixed_wing`): a senseFly Swinglet CAM
#: class airframe flying 80 m above the take-off with a compact camera.
FIXED_WING_DEFAULTS: dict[str, Any] = {
    "platform": "fixed-wing",
    "frames": 30,
    "strips": 3,
    "altitude_m": 80.0,
    "forward_overlap": 0.6,
    "side_overlap": 0.3,
    "attitude_jitter_deg": (3.0, 2.0, 2.0),
    "position_jitter_m": (1.5, 1.0),
}


@dataclass
class SimParams:
    """Parameters of a simulated flight (scene, camera, flight, GNSS, rendering).

    Lengths are metres, angles degrees, pixels in OpenCV's convention; the
    world is the projected CRS ``crs`` (easting, northing, up). Every field
    has a default, so ``SimParams()`` is the standard flight and
    ``SimParams(frames=12, width=1024, height=768)`` a small one.
    """

    # --- flight plan -------------------------------------------------------
    platform: str = "multirotor"
    """``"multirotor"`` (gimballed nadir camera, serpentine with stops) or ``"fixed-wing"`` (camera
    fixed to the airframe, banked turns between the strips; see :meth:`fixed_wing` for its defaults)."""
    frames: int = 20
    """Number of frames in the flight (multirotor: split over the strips, earlier strips get the
    extras; fixed-wing: at equal spacing along the strips and the turns, which set the strips' length)."""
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
    """Time between consecutive frames of a strip (s; multirotor: a fixed-wing's follows from its
    speed)."""
    strip_turn_s: float = 8.0
    """Extra time for the turn between two strips (s; multirotor: a fixed-wing flies its turns)."""
    start_time: str = "2024-06-21T10:00:00"
    """Capture time of the first frame (ISO 8601, local camera time as DJI writes it)."""
    attitude_jitter_deg: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """One-sigma random deviation of the true (roll, pitch, yaw) from the plan (degrees)."""
    position_jitter_m: tuple[float, float] = (0.5, 0.3)
    """One-sigma (horizontal, vertical) deviation of the true camera centre from the plan (m)."""
    speed_mps: float = 12.0
    """Fixed-wing: ground speed (m/s); frames are taken every forward spacing, in the turns too
    (a multirotor's speed is its frame spacing over ``frame_interval_s``)."""
    bank_deg: float = 35.0
    """Fixed-wing: bank angle of the turns between strips (degrees); the turn radius is that of a
    coordinated turn, ``speed^2 / (g tan bank)``."""
    body_pitch_deg: float = 3.0
    """Fixed-wing: nose-up pitch of the airframe in level flight (degrees); the camera looks that
    much forward of nadir."""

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
    """Peak-to-peak height of the rolling terrain (m; wavelengths 35 to 400 m, over the scene)."""
    relief_m: float = 0.0
    """Peak-to-peak height of the large-scale relief over the flight area (m): a regional slope
    and broad hills and hollows added to the rolling terrain; 0 = none."""
    relief_slope: float = 0.5
    """Share of ``relief_m`` in the regional slope (0 to 1; the rest is hills and hollows)."""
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
    """Cell size of the height field, texture and truth rasters (m); ``None`` = GSD / 2 for a
    multirotor, 3/4 GSD for a fixed-wing (whose turns widen the scene)."""
    margin_m: float = 6.0
    """Scene margin around the union of the frames' footprints (m)."""
    view_limit_deg: float | None = None
    """Largest off-nadir angle (degrees) of the views the detailed scene is built to cover; beyond
    it banked frames see the bare ground continued (no objects, exact depth, not in the true DSM).
    ``None`` = 45 for a fixed-wing, unlimited for a multirotor (whose rays beyond the scene, if
    any, see the sky)."""

    # --- outputs -----------------------------------------------------------
    seed: int = 0
    """Random seed: the same seed and parameters give byte-identical files."""
    name_prefix: str = "SIM_"
    """Frame file names are ``{name_prefix}{index + 1:04d}.JPG``."""
    write_depth: bool = True
    """Write the per-frame true depth maps (``truth/depth/*.npy``)."""
    write_truth_rasters: bool = True
    """Write the true DSM and ortho COGs (``truth/dsm.tif``, ``truth/ortho.tif``)."""
    write_camera_file: bool = True
    """Write ``camera.json`` (the true intrinsics); ``False`` leaves them to the EXIF."""
    exif_style: str = "auto"
    """``"dji"``: EXIF with the 35 mm focal length and a DJI-like XMP (gimbal, relative altitude);
    ``"compact"``: a compact camera's EXIF (focal length in mm, focal-plane resolution, no 35 mm
    value, no XMP); ``"auto"``: dji for a multirotor, compact for a fixed-wing."""
    focal_plane_exif: bool = True
    """Compact EXIF: write FocalPlaneX/YResolution (the sensor's pixel density); ``False`` leaves
    the sensor width to a camera database."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes copied into ``truth/poses.json``."""

    # ------------------------------------------------------------------------
    @classmethod
    def fixed_wing(cls, **overrides: Any) -> SimParams:
        """A fixed-wing flight: :data:`FIXED_WING_DEFAULTS` (30 frames, 3 strips, 80 m, 60 %/30 %
        overlap, larger attitude and track jitter) with ``overrides`` on top."""
        return cls(**{**FIXED_WING_DEFAULTS, **overrides})

    def validate(self) -> SimParams:
        """Check every value; raises :class:`ZedmapError` (one line) for a bad one."""

        def bad(msg: str) -> ZedmapError:
            return ZedmapError(f"simulate: {msg}")

        if self.platform not in PLATFORMS:
            raise bad(f"platform must be one of {', '.join(PLATFORMS)} (got {self.platform!r})")
        if self.exif_style not in EXIF_STYLES:
            raise bad(f"EXIF style must be one of {', '.join(EXIF_STYLES)} (got {self.exif_style!r})")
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
        if not (0.0 <= self.relief_m <= 200.0):
            raise bad(f"relief must be 0 to 200 m (got {self.relief_m})")
        if not (0.0 <= self.relief_slope <= 1.0):
            raise bad(f"relief slope share must be 0 to 1 (got {self.relief_slope})")
        if self.relief_m > 0 and self.altitude_m - self.relief_m < 10.0:
            raise bad(f"altitude {self.altitude_m:g} m leaves less than 10 m over a relief of "
                      f"{self.relief_m:g} m")
        if not (3.0 <= self.speed_mps <= 40.0):
            raise bad(f"speed must be 3 to 40 m/s (got {self.speed_mps})")
        if not (5.0 <= self.bank_deg <= 60.0):
            raise bad(f"bank angle must be 5 to 60 degrees (got {self.bank_deg})")
        if not (-15.0 <= self.body_pitch_deg <= 15.0):
            raise bad(f"body pitch must be -15 to 15 degrees (got {self.body_pitch_deg})")
        if self.view_limit_deg is not None and not (20.0 <= self.view_limit_deg <= 80.0):
            raise bad(f"view limit must be 20 to 80 degrees off nadir (got {self.view_limit_deg})")
        if self.building_height_m is not None:
            if len(self.building_height_m) != 2:
                raise bad("building heights must be a range (lowest, highest) in m")
            lo, hi = self.building_height_m
            if not (2.0 <= lo <= hi <= 100.0):
                raise bad("building heights must be a range within 2 to 100 m")
            if hi > 0.8 * (self.altitude_m - self.relief_m):
                raise bad(
                    f"buildings up to {hi:g} m need an altitude of at least "
                    f"{hi / 0.8 + self.relief_m:.0f} m"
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
        if self.is_fixed_wing:
            from .fixedwing import check_fixed_wing

            check_fixed_wing(self)
        return self

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy of every parameter."""
        return dataclasses.asdict(self)

    # Derived quantities ---------------------------------------------------
    @property
    def is_fixed_wing(self) -> bool:
        return self.platform == "fixed-wing"

    @property
    def exif_kind(self) -> str:
        """The EXIF style in use: ``"dji"`` or ``"compact"``."""
        if self.exif_style != "auto":
            return self.exif_style
        return "compact" if self.is_fixed_wing else "dji"

    @property
    def view_limit(self) -> float | None:
        """The off-nadir limit of the detailed scene in use (degrees; ``None`` = none)."""
        if self.view_limit_deg is not None:
            return float(self.view_limit_deg)
        return FIXED_WING_VIEW_LIMIT_DEG if self.is_fixed_wing else None

    @property
    def building_heights(self) -> tuple[float, float]:
        """The building height range in use (m): by default 3 to 25 m, capped at 60 % of the
        altitude over the highest ground (the take-off ground plus the relief)."""
        if self.building_height_m is not None:
            return (float(self.building_height_m[0]), float(self.building_height_m[1]))
        hi = min(25.0, 0.6 * (self.altitude_m - self.relief_m))
        return (min(3.0, hi), hi)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels from the 35 mm equivalent (diagonal definition)."""
        return self.focal_35mm / DIAGONAL_35MM * math.hypot(self.width, self.height)

    @property
    def gsd_m(self) -> float:
        """Ground sample distance at nadir on ground at the take-off elevation (m/pixel)."""
        return self.altitude_m / self.focal_px
