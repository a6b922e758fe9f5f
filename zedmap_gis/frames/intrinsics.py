"""Camera intrinsics: from a camera file, else a chain of EXIF steps, else a default.

Each step names itself in the camera's ``source`` (run log, ``report.json``,
``poses.json``): ``camera-file``; EXIF focal length in mm with the sensor width from
``exif-focal-plane`` (FocalPlaneXResolution), ``exif-sensor-database`` (the shipped
database, :mod:`.sensors`) or ``exif-sensor-table``; ``exif-35mm``; and
``default-focal-ratio`` (0.85 x the long side). All but the camera file are
``guessed``: bundle adjustment refines their focal length and radial distortion.

Camera file (JSON), pixels of the full-resolution frame::

    {"width": 4000, "height": 3000,            # optional: checked against frames
     "fx": 2300.0, "fy": 2300.0, "cx": 1999.5, "cy": 1499.5,
     "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}

The principal point uses OpenCV's pixel-centre convention (the image centre
is ``((width - 1) / 2, (height - 1) / 2)``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from ..errors import ZedmapError
from ..model import CameraModel, Frame
from .sensors import SensorEntry, lookup_sensor, sensor_key

REQUIRED_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")

#: Focal length over the long side when EXIF gives none (OpenSfM's and ODM's default).
DEFAULT_FOCAL_RATIO = 0.85
#: Sensor widths (mm) a FocalPlaneXResolution may imply; outside, the tag is ignored.
SENSOR_WIDTH_RANGE_MM = (1.0, 80.0)
#: FocalPlaneXResolution and the sensor database disagreeing by more than this (relative)
#: means the tag is for another image size than EXIF states: the database is used.
FOCAL_PLANE_TOLERANCE = 0.10

_DIAGONAL_35MM = math.hypot(36.0, 24.0)  # 43.27 mm


def read_camera_file(path: str | Path) -> CameraModel:
    """Read a camera JSON file. Raises :class:`ZedmapError` naming missing keys."""
    path = Path(path)
    if not path.is_file():
        raise ZedmapError("camera file not found", path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ZedmapError(f"camera file is not valid JSON ({exc.msg}, line {exc.lineno})", path) from None
    if not isinstance(data, dict):
        raise ZedmapError("camera file must hold a JSON object", path)
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ZedmapError(f"camera file lacks key(s): {', '.join(missing)}", path)
    try:
        values = {k: float(data[k]) for k in REQUIRED_KEYS}
    except (TypeError, ValueError):
        raise ZedmapError("camera file values must be numbers", path) from None
    if values["fx"] <= 0 or values["fy"] <= 0:
        raise ZedmapError("camera file: fx and fy must be positive", path)
    width = int(data.get("width", 0) or 0)
    height = int(data.get("height", 0) or 0)
    if width <= 0 or height <= 0:  # size taken from the frames later
        width = int(round(2 * values["cx"] + 1))
        height = int(round(2 * values["cy"] + 1))
    return CameraModel(width=width, height=height, source=f"camera-file ({path.name})", guessed=False, **values)


def _centred(w: int, h: int, f_px: float, source: str) -> CameraModel:
    return CameraModel(width=w, height=h, fx=f_px, fy=f_px, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0,
                       source=source, guessed=True)


def _focal_plane_step(frame: Frame, entry: SensorEntry | None, notes: list[str]) -> CameraModel | None:
    """(a) FocalLength with the sensor's pixel density (FocalPlaneXResolution), which is for
    the EXIF image size: scaled to the file's own size when the file was resized."""
    density = frame.focal_plane_px_per_mm
    if not (frame.focal_mm and density):
        return None
    w, h = frame.pixel_size
    exif_long = max(frame.exif_size) if frame.exif_size else max(w, h)
    sensor_mm = exif_long / density
    lo, hi = SENSOR_WIDTH_RANGE_MM
    if not lo <= sensor_mm <= hi:
        notes.append(f"FocalPlaneXResolution implies a {sensor_mm:.3g} mm sensor: ignored")
        return None
    if entry is not None and abs(sensor_mm / entry.width_mm - 1.0) > FOCAL_PLANE_TOLERANCE:
        notes.append(f"FocalPlaneXResolution implies a {sensor_mm:.3g} mm sensor, the sensor database "
                     f"{entry.width_mm:g} mm ({entry.key}): the database is used")
        return None
    f_px = frame.focal_mm * density * max(w, h) / exif_long
    return _centred(w, h, f_px, f"exif-focal-plane ({frame.focal_mm:g} mm; FocalPlaneXResolution "
                                f"{density:.4g} px/mm at {exif_long} px: {sensor_mm:.3f} mm sensor)")


def camera_from_exif(frame: Frame, notes: list[str] | None = None) -> CameraModel | None:
    """Intrinsics from EXIF, the first step of the chain that applies, at the file's own size:

    the focal length in mm with the sensor width from (a) FocalPlaneXResolution
    (``exif-focal-plane``), (b) the shipped sensor database (``exif-sensor-database``)
    or zedmap's table of drone cameras it lacks (``exif-sensor-table``); else (c) the
    35 mm equivalent focal length (``exif-35mm``, diagonal definition). ``None`` when
    none applies; ``notes`` collects why a step with data was passed over. The result
    has ``guessed=True`` (bundle adjustment refines it), a centred principal point and
    no distortion.
    """
    notes = notes if notes is not None else []
    w, h = frame.pixel_size
    entry = lookup_sensor(frame.make, frame.model)
    cam = _focal_plane_step(frame, entry, notes)
    if cam is not None:
        return cam
    if frame.focal_mm and entry is not None:
        kind = "database" if entry.table == "database" else "table"
        return _centred(w, h, frame.focal_mm / entry.width_mm * max(w, h),
                        f"exif-sensor-{kind} ({frame.focal_mm:g} mm; {entry.key}: {entry.width_mm:g} mm sensor)")
    if frame.focal_mm:
        notes.append(f"camera {sensor_key(frame.make, frame.model)!r} not in the sensor database"
                     if frame.model else "EXIF names no camera model to find its sensor width")
    if frame.focal_35mm:
        return _centred(w, h, frame.focal_35mm / _DIAGONAL_35MM * math.hypot(w, h),
                        f"exif-35mm ({frame.focal_35mm:g} mm equivalent)")
    return None


def default_camera(frame: Frame) -> CameraModel:
    """The last resort: a focal length of :data:`DEFAULT_FOCAL_RATIO` x the long side
    (``default-focal-ratio``, guessed; bundle adjustment refines it)."""
    w, h = frame.pixel_size
    return _centred(w, h, DEFAULT_FOCAL_RATIO * max(w, h),
                    f"default-focal-ratio ({DEFAULT_FOCAL_RATIO:g} x {max(w, h)} px: EXIF has no usable focal length)")


def camera_at_size(camera: CameraModel, width: int, height: int) -> CameraModel:
    """``camera`` for the same view resized to ``width`` x ``height`` pixels (each axis
    scaled on its own, pixel-centre convention)."""
    if (camera.width, camera.height) == (width, height):
        return camera
    sx, sy = width / camera.width, height / camera.height
    return dataclasses.replace(camera, width=width, height=height, fx=camera.fx * sx, fy=camera.fy * sy,
                               cx=(camera.cx + 0.5) * sx - 0.5, cy=(camera.cy + 0.5) * sy - 0.5)


def resolve_camera(frame: Frame, camera_file: CameraModel | None, notes: list[str] | None = None) -> CameraModel:
    """The intrinsics for one frame at its file's own size: the chain's first step that applies.

    A camera file wins; it is rescaled if the frame is a uniformly resized copy of
    the calibrated size, and rejected (:class:`ZedmapError`) if the aspect ratio
    differs. Without one, :func:`camera_from_exif`, then :func:`default_camera`:
    never an error for EXIF that lacks a field.
    """
    w, h = frame.pixel_size
    if camera_file is not None:
        if (camera_file.width, camera_file.height) == (w, h):
            return camera_file
        sx = w / camera_file.width
        sy = h / camera_file.height
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise ZedmapError(
                f"frame is {w}x{h} but the camera file is for {camera_file.width}x{camera_file.height}",
                frame.path,
            )
        return camera_file.scaled(sx)
    cam = camera_from_exif(frame, notes)
    return cam if cam is not None else default_camera(frame)


def write_camera_file(path: str | Path, camera: CameraModel) -> None:
    """Write a camera JSON file in the format :func:`read_camera_file` reads."""
    keys = ("width", "height", *REQUIRED_KEYS)
    data = {k: getattr(camera, k) for k in keys}
    Path(path).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
