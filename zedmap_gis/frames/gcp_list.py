"""Reading ground-control lists: OpenDroneMap's ``gcp_list.txt``.

The first non-comment line is the CRS of the marker coordinates
(``EPSG:32633``, ``WGS84 UTM 33N``, a proj string or WKT); every other line is
``geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extra fields...]`` with
``#`` starting a comment. Coordinates are metres in that CRS (longitude,
latitude in degrees for a geographic CRS; heights are never transformed);
``im_x im_y`` are pixels of the image file as it is (a resized copy's own pixels)
in OpenCV's convention (centre of the top-left pixel at 0, 0). Lines without a name are grouped by
their coordinates.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ZedmapError


@dataclass
class GcpObservation:
    """One image observation of a marker: pixel (u, v) in image ``image`` (file name)."""

    name: str
    image: str
    uv: np.ndarray
    line: int


@dataclass
class GcpList:
    """A parsed GCP list: marker reference coordinates (in ``crs``) and their observations."""

    crs: str
    path: Path | None
    markers: dict[str, np.ndarray] = field(default_factory=dict)
    observations: list[GcpObservation] = field(default_factory=list)

    def to_crs(self, target: str | None) -> dict[str, np.ndarray]:
        """Marker coordinates (x, y, z) in ``target`` (metres; z passed through)."""
        if target is None or _same_crs(self.crs, target):
            return {k: v.copy() for k, v in self.markers.items()}
        from pyproj import Transformer

        tr = Transformer.from_crs(self.crs, target, always_xy=True)
        out = {}
        for k, v in self.markers.items():
            x, y = tr.transform(v[0], v[1])
            out[k] = np.array([float(x), float(y), float(v[2])])
        return out


_UTM_RE = re.compile(r"^\s*WGS\s*-?\s*84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.IGNORECASE)


def parse_crs_line(text: str) -> str:
    """A CRS line of a GCP list to a pyproj-readable string; ``ValueError`` if unknown."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    t = text.strip()
    m = _UTM_RE.match(t)
    if m:
        zone = int(m.group(1))
        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone {zone} out of range")
        return f"EPSG:{(32600 if m.group(2).upper() == 'N' else 32700) + zone}"
    try:
        crs = CRS.from_user_input(t)
    except CRSError as exc:
        raise ValueError(str(exc).splitlines()[0]) from None
    code = crs.to_epsg()
    return f"EPSG:{code}" if code is not None else crs.to_wkt()


def parse_gcp_list(path: str | Path) -> GcpList:
    """Read an OpenDroneMap GCP list; errors are one line naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ZedmapError("GCP list not found", path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ZedmapError(f"cannot read GCP list ({exc})", path) from None
    crs: str | None = None
    gl: GcpList | None = None
    seen: dict[str, tuple[np.ndarray, int]] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if crs is None:
            try:
                crs = parse_crs_line(line)
            except ValueError as exc:
                raise ZedmapError(f"line {lineno}: unknown CRS {line!r} ({exc})", path) from None
            gl = GcpList(crs=crs, path=path)
            continue
        parts = line.split()
        if len(parts) < 6:
            raise ZedmapError(
                f"line {lineno}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', "
                f"got {len(parts)} field(s)", path)
        try:
            vals = [float(p) for p in parts[:5]]
        except ValueError:
            raise ZedmapError(f"line {lineno}: the first five fields must be numbers: {line!r}", path) from None
        if not all(math.isfinite(v) for v in vals):
            raise ZedmapError(f"line {lineno}: coordinates must be finite numbers", path)
        geo = np.array(vals[:3])
        uv = np.array(vals[3:5])
        image = parts[5]
        name = parts[6] if len(parts) > 6 else f"{geo[0]:.3f}_{geo[1]:.3f}_{geo[2]:.3f}"
        if name in seen:
            prev, prev_line = seen[name]
            if np.max(np.abs(prev - geo)) > 1e-6:
                raise ZedmapError(
                    f"line {lineno}: marker {name!r} has coordinates different from line {prev_line}", path)
        else:
            seen[name] = (geo, lineno)
            assert gl is not None
            gl.markers[name] = geo
        assert gl is not None
        gl.observations.append(GcpObservation(name=name, image=image, uv=uv, line=lineno))
    if gl is None:
        raise ZedmapError("GCP list is empty (no CRS line)", path)
    if not gl.observations:
        raise ZedmapError("GCP list has a CRS line but no observations", path)
    return gl



def _same_crs(a: str | None, b: str | None) -> bool:
    if a is None or b is None:
        return True
    if a == b:
        return True
    from pyproj import CRS

    return CRS.from_user_input(a) == CRS.from_user_input(b)
