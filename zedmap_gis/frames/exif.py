"""Read one frame's metadata: EXIF (GPS, time, focal length, camera) and DJI XMP.

Only the file header and a fast reduced-size decode are touched, so that a
truncated or corrupt image is caught at ingestion, before it joins a cluster.
"""

from __future__ import annotations

import re
import warnings
from datetime import datetime
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from ..errors import FrameError
from ..model import Attitude, Frame, GnssFix
from .sensors import clean_text

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".tif", ".tiff"}

# EXIF tag numbers (TIFF/EXIF 2.3).
_MAKE, _MODEL, _DATETIME, _ORIENTATION = 0x010F, 0x0110, 0x0132, 0x0112
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_DATETIME_ORIGINAL, _SUBSEC_ORIGINAL = 0x9003, 0x9291
_FOCAL_LENGTH, _FOCAL_35MM = 0x920A, 0xA405
_PIXEL_X, _PIXEL_Y = 0xA002, 0xA003
_FOCAL_PLANE_XRES, _FOCAL_PLANE_UNIT = 0xA20E, 0xA210
#: FocalPlaneResolutionUnit as EXIF and exiftool read it -> millimetres per unit
#: (2 inch, the EXIF default; 3 cm; 4 mm; 5 micrometre).
MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON, _GPS_ALT_REF, _GPS_ALT = 1, 2, 3, 4, 5, 6

_XMP_NUMBER = r"([+-]?\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)"


def is_image_file(path: Path) -> bool:
    """True for the file types the pipeline reads (JPEG, TIFF)."""
    return path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith(".")


def _rational(value: object) -> float:
    try:
        return float(value)  # PIL's IFDRational supports float()
    except (TypeError, ValueError, ZeroDivisionError):
        num, den = value  # type: ignore[misc]
        return float(num) / float(den)


def _dms(values: object) -> float:
    d, m, s = (_rational(v) for v in values)  # type: ignore[union-attr]
    return d + m / 60.0 + s / 3600.0


def parse_exif_time(text: object, subsec: object = None) -> datetime | None:
    if not isinstance(text, str):
        return None
    text = text.strip().rstrip("\x00")
    for fmt in ("%Y:%m:%d %H:%M:%S", "%Y-%m-%d %H:%M:%S", "%Y-%m-%dT%H:%M:%S"):
        try:
            t = datetime.strptime(text[:19], fmt)
        except ValueError:
            continue
        if isinstance(subsec, str) and subsec.strip().isdigit():
            digits = subsec.strip()[:6].ljust(6, "0")
            t = t.replace(microsecond=int(digits))
        return t
    return None


def _xmp_value(xmp: str, key: str) -> float | None:
    """A numeric XMP property in attribute or element form (any namespace prefix)."""
    for pattern in (
        rf'[\w-]*:{key}\s*=\s*"{_XMP_NUMBER}"',
        rf"<[\w-]*:{key}>\s*{_XMP_NUMBER}\s*</",
    ):
        m = re.search(pattern, xmp)
        if m:
            return float(m.group(1))
    return None


def _xmp_text(img: Image.Image, path: Path) -> str:
    raw = img.info.get("xmp") or img.info.get("XML:com.adobe.xmp")
    if raw is None and img.format == "JPEG":
        # Older Pillow: scan the APP1 segments in the file header.
        with open(path, "rb") as fh:
            head = fh.read(256 * 1024)
        i = head.find(b"<x:xmpmeta")
        j = head.find(b"</x:xmpmeta>", i)
        raw = head[i : j + 12] if i >= 0 and j > i else None
    if raw is None:
        return ""
    return raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else str(raw)


def parse_dji_xmp(xmp: str) -> tuple[float | None, Attitude | None, Attitude | None, float | None]:
    """DJI XMP: (relative altitude m, gimbal attitude, flight attitude, absolute altitude m)."""
    if not xmp:
        return None, None, None, None
    rel = _xmp_value(xmp, "RelativeAltitude")
    absolute = _xmp_value(xmp, "AbsoluteAltitude")

    def attitude(prefix: str) -> Attitude | None:
        yaw = _xmp_value(xmp, f"{prefix}YawDegree")
        pitch = _xmp_value(xmp, f"{prefix}PitchDegree")
        roll = _xmp_value(xmp, f"{prefix}RollDegree")
        if yaw is None and pitch is None:
            return None
        return Attitude(yaw or 0.0, pitch if pitch is not None else 0.0, roll or 0.0)

    return rel, attitude("Gimbal"), attitude("Flight"), absolute


def _check_decodes(img: Image.Image, path: Path) -> None:
    """Decode a reduced copy to catch truncated or corrupt image data."""
    try:
        if img.format == "JPEG":
            img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            img.load()
    except (OSError, SyntaxError, ValueError) as exc:
        raise FrameError(f"image data is truncated or corrupt ({exc})", path) from None


def _focal_plane_density(exif_ifd: dict) -> float | None:
    """FocalPlaneXResolution in pixels per millimetre (``None`` when absent or unusable)."""
    raw = exif_ifd.get(_FOCAL_PLANE_XRES)
    if raw is None:
        return None
    try:
        per_unit = _rational(raw)
        unit = exif_ifd.get(_FOCAL_PLANE_UNIT, 2)
        unit = int(unit[0] if isinstance(unit, (tuple, list)) else unit)
    except (TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    mm = MM_PER_UNIT.get(unit)
    if mm is None or not per_unit > 0 or per_unit != per_unit:
        return None
    return per_unit / mm


def read_frame(path: str | Path, decode: bool = True) -> Frame:
    """Read a frame's size and metadata. Raises :class:`FrameError` for unusable files.

    GNSS comes from the EXIF GPS block (latitude/longitude in degrees, altitude
    in metres as recorded, negative below the reference when ``GPSAltitudeRef``
    is 1); attitude and relative altitude from DJI's XMP when present.
    ``decode=False`` reads the header only (no check of the image data: a scan).
    """
    path = Path(path)
    if not path.is_file():
        raise FrameError("no such file", path)
    if path.stat().st_size == 0:
        raise FrameError("file is empty", path)
    try:
        img = Image.open(path)
    except UnidentifiedImageError:
        raise FrameError("not an image (unrecognised format)", path) from None
    except OSError as exc:
        raise FrameError(f"cannot open image ({exc})", path) from None
    with img:
        if img.format not in ("JPEG", "TIFF", "MPO"):
            raise FrameError(f"unsupported image format {img.format}; use JPEG or TIFF", path)
        width, height = img.size
        try:
            exif = img.getexif()
        except Exception as exc:
            exif = Image.Exif()
            warn = f"EXIF block unreadable ({exc})"
        else:
            warn = None
        xmp = _xmp_text(img, path)
        if decode:
            _check_decodes(img, path)

    frame = Frame(path=path, name=path.name, width=width, height=height)
    if warn:
        frame.warnings.append(warn)
    if not exif:
        frame.warnings.append("image has no EXIF metadata")

    frame.make = clean_text(exif.get(_MAKE))
    frame.model = clean_text(exif.get(_MODEL))
    if exif.get(_ORIENTATION) not in (None, 1):
        frame.warnings.append(
            f"EXIF orientation {exif.get(_ORIENTATION)} ignored: pixels are used as stored"
        )

    exif_ifd = exif.get_ifd(_EXIF_IFD) if exif else {}
    frame.capture_time = parse_exif_time(
        exif_ifd.get(_DATETIME_ORIGINAL) or exif.get(_DATETIME), exif_ifd.get(_SUBSEC_ORIGINAL)
    )
    if exif_ifd.get(_FOCAL_LENGTH) is not None:
        try:
            f = _rational(exif_ifd[_FOCAL_LENGTH])
            frame.focal_mm = f if f > 0 else None
        except (ZeroDivisionError, TypeError, ValueError):
            pass
    ew, eh = exif_ifd.get(_PIXEL_X), exif_ifd.get(_PIXEL_Y)
    if isinstance(ew, int) and isinstance(eh, int) and ew > 0 and eh > 0:
        frame.exif_size = (ew, eh)
        if (ew, eh) != (width, height):
            frame.warnings.append(
                f"EXIF says {ew}x{eh} but the pixels are {width}x{height} (rotated or resized after "
                "capture?): the stored pixels are used"
            )
    frame.focal_plane_px_per_mm = _focal_plane_density(exif_ifd)
    f35 = exif_ifd.get(_FOCAL_35MM)
    if f35:
        try:
            f35 = _rational(f35)
            frame.focal_35mm = f35 if f35 > 0 else None
        except (ZeroDivisionError, TypeError, ValueError):
            pass

    gps = exif.get_ifd(_GPS_IFD) if exif else {}
    if gps.get(_GPS_LAT) and gps.get(_GPS_LON):
        try:
            lat = _dms(gps[_GPS_LAT]) * (-1.0 if str(gps.get(_GPS_LAT_REF, "N"))[:1] == "S" else 1.0)
            lon = _dms(gps[_GPS_LON]) * (-1.0 if str(gps.get(_GPS_LON_REF, "E"))[:1] == "W" else 1.0)
            alt = None
            if gps.get(_GPS_ALT) is not None:
                alt = _rational(gps[_GPS_ALT])
                ref = gps.get(_GPS_ALT_REF, 0)
                if ref in (1, b"\x01"):
                    alt = -alt
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (lat == 0 and lon == 0):
                frame.warnings.append(f"GPS position ({lat}, {lon}) is invalid and ignored")
            else:
                frame.gnss = GnssFix(lat=lat, lon=lon, altitude=alt, source="exif")
        except (ValueError, TypeError, ZeroDivisionError) as exc:
            frame.warnings.append(f"GPS block unreadable ({exc})")

    rel, gimbal, flight, _absolute = parse_dji_xmp(xmp)
    frame.relative_altitude = rel
    frame.gimbal = gimbal
    frame.flight = flight
    return frame
