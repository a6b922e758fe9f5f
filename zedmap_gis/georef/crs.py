"""Coordinate reference systems: WGS84 GNSS fixes to the project's metric CRS."""

from __future__ import annotations

import math

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from ..errors import ConfigError


def utm_epsg(lat: float, lon: float) -> int:
    """EPSG code of the WGS84 UTM zone containing (lat, lon): 326xx north, 327xx south."""
    zone = int(math.floor((lon + 180.0) / 6.0)) % 60 + 1
    # Norway and Svalbard exceptions of the UTM grid.
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat < 84.0:
        for lo, hi, z in ((0, 9, 31), (9, 21, 33), (21, 33, 35), (33, 42, 37)):
            if lo <= lon < hi:
                zone = z
    return (32600 if lat >= 0 else 32700) + zone


def resolve_crs(name: str, lat: float | None = None, lon: float | None = None) -> CRS:
    """The project CRS: ``"auto"`` picks the UTM zone of (lat, lon); else any pyproj string.

    Raises :class:`ConfigError` for an unknown or non-metric (geographic) CRS.
    """
    if name in ("auto", "", None):
        if lat is None or lon is None:
            raise ConfigError("crs 'auto' needs a GNSS fix to choose the UTM zone")
        return CRS.from_epsg(utm_epsg(lat, lon))
    try:
        crs = CRS.from_user_input(name)
    except CRSError as exc:
        raise ConfigError(f"unknown CRS {name!r}: {exc}") from None
    if not crs.is_projected:
        raise ConfigError(f"CRS {name!r} is not a projected (metric) CRS")
    unit = crs.axis_info[0].unit_name if crs.axis_info else "metre"
    if unit not in ("metre", "meter", "m"):
        raise ConfigError(f"CRS {name!r} has units of {unit!r}; a metric CRS is needed")
    return crs


def crs_string(crs: CRS) -> str:
    """Short stable name for a CRS: ``EPSG:xxxx`` when it has one, else WKT."""
    code = crs.to_epsg()
    return f"EPSG:{code}" if code is not None else crs.to_wkt()


class GeoConverter:
    """WGS84 (lat, lon, altitude) to the project CRS (x, y, z), metres."""

    def __init__(self, crs: CRS) -> None:
        self.crs = crs
        self._fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
        self._inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)

    def to_projected(
        self, lat: np.ndarray | float, lon: np.ndarray | float, alt: np.ndarray | float
    ) -> np.ndarray:
        """(N, 3) projected coordinates; altitude is passed through unchanged."""
        x, y = self._fwd.transform(np.atleast_1d(lon), np.atleast_1d(lat))
        z = np.broadcast_to(np.atleast_1d(np.asarray(alt, dtype=float)), np.shape(x))
        return np.column_stack([x, y, z]).astype(float)

    def to_geographic(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projected (x, y) back to (lat, lon) degrees."""
        lon, lat = self._inv.transform(np.atleast_1d(x), np.atleast_1d(y))
        return np.asarray(lat), np.asarray(lon)
