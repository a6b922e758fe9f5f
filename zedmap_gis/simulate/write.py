"""Files of a simulated flight, in the forms the ingestion reads.

* frames: JPEG with EXIF (make/model, capture time with sub-seconds, focal
  length in mm and in 35 mm terms, GPS latitude/longitude/altitude) and a
  DJI-like XMP packet (``drone-dji:RelativeAltitude``, gimbal and flight
  angles as attributes), read by :func:`zedmap_gis.frames.read_frame`; or,
  in the compact style (a fixed-wing's camera), the EXIF of a Canon compact:
  focal length in mm, focal-plane resolution, GPS, no 35 mm value, no XMP;
* ``gnss.csv`` (:func:`zedmap_gis.frames.gnss_csv.write_gnss_csv`) and
  ``camera.json`` (:func:`zedmap_gis.frames.intrinsics.write_camera_file`);
* ground truth: ``truth/poses.json``, ``truth/dsm.tif`` and
  ``truth/ortho.tif`` (COGs), ``truth/depth/<frame stem>.npy``,
  ``truth/markers.csv`` and OpenDroneMap's ``gcp_list.txt``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from ..frames.gnss_csv import write_gnss_csv
from ..frames.intrinsics import write_camera_file
from ..georef.crs import GeoConverter
from ..io import atomic_path, write_cog, write_json_atomic, write_text_atomic
from ..model import CameraModel, GnssFix, Raster
from .flight import FrameState
from .objects import Marker
from .params import DIAGONAL_35MM, SENSOR_WIDTH_MM
from .scene import Scene

# Truth rasters are large (cells of GSD / 2): DEFLATE level 1 writes them ~3x faster than the
# default level 6 for ~10 % larger files.
_FAST_DEFLATE = {"LEVEL": "1"}

MAKE = "ZEDMAP"
MODEL = "SIMULATOR"
#: The compact style's camera (as its EXIF spells it) and its sensor width (mm, the long side, as
#: in OpenSfM's sensor database), the camera of the senseFly Swinglet CAM flight in shared/data/seneca.
COMPACT_MAKE = "Canon"
COMPACT_MODEL = "Canon PowerShot ELPH 300 HS"
COMPACT_SENSOR_WIDTH_MM = 6.16

# EXIF tags
_MAKE, _MODEL, _ORIENTATION, _SOFTWARE, _DATETIME = 0x010F, 0x0110, 0x0112, 0x0131, 0x0132
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_EXPOSURE_TIME, _DT_ORIGINAL, _DT_DIGITIZED = 0x829A, 0x9003, 0x9004
_SUBSEC_ORIGINAL, _SUBSEC_DIGITIZED = 0x9291, 0x9292
_FOCAL_LENGTH, _PIXEL_X, _PIXEL_Y, _FOCAL_35MM = 0x920A, 0xA002, 0xA003, 0xA405
_FOCAL_PLANE_X, _FOCAL_PLANE_Y, _FOCAL_PLANE_UNIT = 0xA20E, 0xA20F, 0xA210


def focal_mm(camera: CameraModel, sensor_width_mm: float = SENSOR_WIDTH_MM) -> float:
    """EXIF focal length (mm) on a sensor ``sensor_width_mm`` wide (the long side; by default
    the SIMULATOR's 6.17 mm): ``fx * sensor width / long side``."""
    return camera.fx * sensor_width_mm / max(camera.width, camera.height)


def focal_plane_resolution(camera: CameraModel, sensor_width_mm: float) -> float:
    """EXIF FocalPlaneX/YResolution (pixels per inch, square pixels) of the sensor."""
    return max(camera.width, camera.height) / (sensor_width_mm / 25.4)


def focal_35mm(camera: CameraModel) -> float:
    """35 mm equivalent focal length (mm, diagonal definition): ``fx / hypot(w, h) * 43.27``."""
    return camera.fx / math.hypot(camera.width, camera.height) * DIAGONAL_35MM


def _rational(value: float, den: int) -> IFDRational:
    return IFDRational(int(round(abs(value) * den)), den)


def _dms(deg: float) -> tuple[IFDRational, IFDRational, IFDRational]:
    deg = abs(deg)
    d = int(deg)
    m = int((deg - d) * 60.0)
    s = (deg - d - m / 60.0) * 3600.0
    return IFDRational(d, 1), IFDRational(m, 1), _rational(s, 1_000_000)


def exif_block(
    frame: FrameState,
    camera: CameraModel,
    latlon_alt: tuple[float, float, float] | None,
    exposure_s: float = 1.0 / 1000.0,
    style: str = "dji",
    focal_plane: bool = True,
) -> Image.Exif:
    """EXIF of one frame; ``latlon_alt`` (WGS84 degrees, m above sea level) or ``None`` (no GPS).

    ``style`` ``"dji"``: the SIMULATOR camera, focal length in mm and in 35 mm terms;
    ``"compact"``: :data:`COMPACT_MODEL`, focal length in mm and (with ``focal_plane``) the
    focal-plane resolution in pixels per inch, no 35 mm value.
    """
    compact = style == "compact"
    ex = Image.Exif()
    stamp = frame.time.strftime("%Y:%m:%d %H:%M:%S")
    sub = f"{frame.time.microsecond:06d}"
    ex[_MAKE] = COMPACT_MAKE if compact else MAKE
    ex[_MODEL] = COMPACT_MODEL if compact else MODEL
    ex[_ORIENTATION] = 1
    ex[_SOFTWARE] = "zedmap_gis simulate"
    ex[_DATETIME] = stamp
    e = ex.get_ifd(_EXIF_IFD)
    e[_EXPOSURE_TIME] = _rational(exposure_s, 1_000_000)
    e[_DT_ORIGINAL] = stamp
    e[_DT_DIGITIZED] = stamp
    e[_SUBSEC_ORIGINAL] = sub
    e[_SUBSEC_DIGITIZED] = sub
    if compact:
        e[_FOCAL_LENGTH] = _rational(focal_mm(camera, COMPACT_SENSOR_WIDTH_MM), 1_000_000)
        if focal_plane:
            res = _rational(focal_plane_resolution(camera, COMPACT_SENSOR_WIDTH_MM), 1_000_000)
            e[_FOCAL_PLANE_X] = res
            e[_FOCAL_PLANE_Y] = res
            e[_FOCAL_PLANE_UNIT] = 2  # inch
    else:
        e[_FOCAL_LENGTH] = _rational(focal_mm(camera), 1_000_000)
        e[_FOCAL_35MM] = int(round(focal_35mm(camera)))
    e[_PIXEL_X] = int(camera.width)
    e[_PIXEL_Y] = int(camera.height)
    if latlon_alt is not None:
        lat, lon, alt = latlon_alt
        g = ex.get_ifd(_GPS_IFD)
        g[0] = b"\x02\x03\x00\x00"
        g[1] = "N" if lat >= 0 else "S"
        g[2] = _dms(lat)
        g[3] = "E" if lon >= 0 else "W"
        g[4] = _dms(lon)
        g[5] = b"\x00" if alt >= 0 else b"\x01"
        g[6] = _rational(alt, 10_000)
    return ex


def _signed(v: float, digits: int = 2) -> str:
    return f"{v:+.{digits}f}"


def xmp_packet(frame: FrameState, absolute_altitude: float | None) -> bytes:
    """A DJI-like XMP packet with the drone-dji attributes the ingestion reads."""
    gy, gp, gr = frame.gimbal
    fy, fp, fr = frame.flight
    date = frame.time.strftime("%Y-%m-%d")
    attrs = [
        f'xmp:ModifyDate="{date}"',
        f'xmp:CreateDate="{date}"',
        f'tiff:Make="{MAKE}"',
        f'tiff:Model="{MODEL}"',
        'dc:format="image/jpeg"',
    ]
    if absolute_altitude is not None:
        attrs.append(f'drone-dji:AbsoluteAltitude="{_signed(absolute_altitude)}"')
    attrs += [
        f'drone-dji:RelativeAltitude="{_signed(frame.relative_altitude)}"',
        f'drone-dji:GimbalRollDegree="{_signed(gr)}"',
        f'drone-dji:GimbalYawDegree="{_signed(gy)}"',
        f'drone-dji:GimbalPitchDegree="{_signed(gp)}"',
        f'drone-dji:FlightRollDegree="{_signed(fr)}"',
        f'drone-dji:FlightYawDegree="{_signed(fy)}"',
        f'drone-dji:FlightPitchDegree="{_signed(fp)}"',
    ]
    body = "\n   ".join(attrs)
    text = (
        '<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n'
        '<x:xmpmeta xmlns:x="adobe:ns:meta/">\n'
        ' <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">\n'
        '  <rdf:Description rdf:about="DJI Meta Data"\n'
        '    xmlns:tiff="http://ns.adobe.com/tiff/1.0/"\n'
        '    xmlns:exif="http://ns.adobe.com/exif/1.0/"\n'
        '    xmlns:xmp="http://ns.adobe.com/xap/1.0/"\n'
        '    xmlns:dc="http://purl.org/dc/elements/1.1/"\n'
        '    xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"\n'
        f"   {body}>\n"
        "  </rdf:Description>\n"
        " </rdf:RDF>\n"
        "</x:xmpmeta>\n"
        '<?xpacket end="w"?>'
    )
    return text.encode("utf-8")


def write_frame(
    path: Path,
    image: np.ndarray,
    frame: FrameState,
    camera: CameraModel,
    latlon_alt: tuple[float, float, float] | None,
    quality: int = 92,
    exposure_s: float = 1.0 / 1000.0,
    style: str = "dji",
    focal_plane: bool = True,
) -> Path:
    """Write one frame (H, W, 3) uint8 RGB as a JPEG with EXIF and, in the ``"dji"`` style,
    XMP (atomically); see :func:`exif_block`."""
    exif = exif_block(frame, camera, latlon_alt, exposure_s, style, focal_plane)
    extra = {}
    if style != "compact":
        extra["xmp"] = xmp_packet(frame, latlon_alt[2] if latlon_alt is not None else None)
    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(
        buf, "JPEG", quality=int(quality), exif=exif, subsampling=1, optimize=False, **extra
    )
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return path


def geodetic(conv: GeoConverter, xyz: np.ndarray) -> tuple[float, float, float]:
    """CRS (x, y, z) to WGS84 (lat, lon) degrees and z unchanged (m above sea level)."""
    lat, lon = conv.to_geographic(np.array([xyz[0]]), np.array([xyz[1]]))
    return float(lat[0]), float(lon[0]), float(xyz[2])


def write_gnss(
    path: Path, frames: Sequence[FrameState], conv: GeoConverter, heading: bool = True
) -> Path:
    """``gnss.csv``: the reported (noisy) fixes and, with ``heading``, the reported gimbal
    heading (a fixed-wing's camera has no gimbal: no yaw column values)."""
    fixes: dict[str, GnssFix] = {}
    for f in frames:
        if f.gnss is None:
            continue
        lat, lon, alt = geodetic(conv, f.gnss)
        fixes[f.name] = GnssFix(lat=lat, lon=lon, altitude=alt, source="csv",
                                yaw=f.gimbal[0] if heading else None)
    with atomic_path(path) as tmp:
        write_gnss_csv(tmp, fixes)
    return path


def write_camera(path: Path, camera: CameraModel) -> Path:
    """``camera.json`` with the true intrinsics and distortion."""
    with atomic_path(path) as tmp:
        write_camera_file(tmp, camera)
    return path


def write_truth_rasters(truth: Path, scene: Scene) -> tuple[Path, Path]:
    """True DSM (float32, m above sea level) and true ortho (RGB uint8) as COGs."""
    g = scene.grid
    tags = {"zedmap_truth": "simulator", "cell_m": f"{g.cell:.6f}", "seed": str(scene.seed)}
    # The scene is a height field of flat-topped columns, one per cell (what the renderer
    # casts rays through): compare_dsm aggregates it by column overlap.
    dsm = write_cog(
        truth / "dsm.tif",
        Raster(scene.heights[None], g.transform, scene.crs, nodata=-9999.0,
               band_names=("elevation",), tags={**tags, "ZEDMAP_SURFACE": "columns"}),
        options=_FAST_DEFLATE,
    )
    albedo = scene.shade_albedo()
    ortho = write_cog(
        truth / "ortho.tif",
        Raster(np.ascontiguousarray(np.moveaxis(albedo, 2, 0)), g.transform, scene.crs,
               nodata=None, band_names=("red", "green", "blue"), tags=tags),
        options=_FAST_DEFLATE,
    )
    return dsm, ortho


def write_depth(path: Path, depth: np.ndarray) -> Path:
    """A true z-depth map (float32 metres along the optical axis, NaN = nothing hit)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, depth.astype(np.float32, copy=False), allow_pickle=False)
    return path


def write_markers(path: Path, markers: Sequence[Marker]) -> Path:
    """``markers.csv``: id, x, y, z (CRS m), surface, size (m), building id."""
    lines = ["id,x,y,z,surface,size_m,building"]
    for m in markers:
        lines.append(
            f"{m.id},{m.x:.4f},{m.y:.4f},{m.z:.4f},{m.surface},{m.size:.3f},"
            f"{'' if m.building is None else m.building}"
        )
    return write_text_atomic(path, "\n".join(lines) + "\n")


def write_gcp_list(
    path: Path, crs: str, observations: Sequence[tuple[Marker, str, float, float]]
) -> Path:
    """OpenDroneMap ``gcp_list.txt``: the CRS, then ``x y z px py image_name id`` per sighting.

    Pixel positions follow OpenCV's convention (centre of the top-left pixel
    at (0, 0)), as OpenSfM reads ODM's GCP files.
    """
    lines = [crs]
    for m, name, u, v in observations:
        lines.append(f"{m.x:.4f} {m.y:.4f} {m.z:.4f} {u:.3f} {v:.3f} {name} {m.id}")
    return write_text_atomic(path, "\n".join(lines) + "\n")


def write_poses(path: Path, data: dict[str, Any]) -> Path:
    return write_json_atomic(path, data)
