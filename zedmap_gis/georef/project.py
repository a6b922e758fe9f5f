"""The project frame: a metric CRS and a local origin, chosen on the first frame.

With GNSS the CRS is ``input.crs`` (``"auto"``: the UTM zone of the first fix)
and the origin the first fix, rounded; every frame's fix is then placed in it
(``frame.position``, metres, CRS minus origin). Without GNSS the run is in an
arbitrary local frame, unless ground control georeferences it at the end
(:func:`control_frame`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..errors import ZedmapError
from ..frames.gcp_list import GcpList
from ..model import Frame, LocalFrame
from .crs import GeoConverter, crs_string, resolve_crs


def rounded_origin(xyz: np.ndarray) -> np.ndarray:
    """A local frame's origin near CRS point ``xyz`` (metres): x, y to 100 m, z to 1 m."""
    return np.array([round(xyz[0], -2), round(xyz[1], -2), round(xyz[2])])


class Placement:
    """Chooses the project frame on the first frame and places each frame's GNSS fix in it.

    ``crs``: the configured CRS name (``input.crs``); ``flight_height``: a user's
    height above ground (metres), which makes a flight without GNSS metric;
    ``log``: the run log (``log(event, **fields)`` and ``log.warning(message)``).
    """

    def __init__(self, crs: str | None, flight_height: float | None, log: Callable[..., Any]) -> None:
        self.crs_name = crs
        self.flight_height = flight_height
        self.log = log
        self.local_frame: LocalFrame | None = None
        self._geo: GeoConverter | None = None

    def place(self, frame: Frame) -> None:
        """Set ``frame.position`` (local metres, or ``None`` without GNSS); the first frame
        sets the project frame."""
        if self.local_frame is None:
            self._choose(frame)
        if frame.gnss is not None and self._geo is not None:
            alt = frame.gnss.altitude
            if alt is None:
                alt = frame.relative_altitude if frame.relative_altitude is not None else 0.0
                frame.warnings.append("GPS has no altitude")
            xyz = self._geo.to_projected(frame.gnss.lat, frame.gnss.lon, alt)[0]
            frame.position = xyz - self.local_frame.origin
        else:
            frame.position = None

    def _choose(self, frame: Frame) -> None:
        if frame.gnss is not None:
            crs = resolve_crs(self.crs_name, frame.gnss.lat, frame.gnss.lon)
            self._geo = GeoConverter(crs)
            alt = frame.gnss.altitude if frame.gnss.altitude is not None else 0.0
            xyz = self._geo.to_projected(frame.gnss.lat, frame.gnss.lon, alt)[0]
            self.local_frame = LocalFrame(crs=crs_string(crs), origin=rounded_origin(xyz))
            self.log("project_frame", **self.local_frame.to_dict())
            return
        metric = self.flight_height is not None
        self.local_frame = LocalFrame(crs=None, origin=np.zeros(3), georeferenced=False, metric=metric)
        self.log.warning(
            "no GNSS on the first frame: the run is not georeferenced (local frame"
            + (", metric from --flight-height)" if metric else ", arbitrary scale)"),
        )


def control_frame(gcp: GcpList, crs: str | None) -> LocalFrame:
    """The project frame of a flight without GNSS, from its ground control points.

    The CRS is ``crs`` (``input.crs``) unless ``"auto"``; then the GCP list's own
    when it is projected, else the UTM zone of its first marker. The origin is
    rounded near the markers' mean (metres).
    """
    from pyproj import CRS, Transformer

    own = CRS.from_user_input(gcp.crs)
    try:
        if crs in ("auto", "", None) and own.is_projected:
            chosen = resolve_crs(gcp.crs)
        elif crs in ("auto", "", None):
            x, y, _ = next(iter(gcp.markers.values()))
            lon, lat = Transformer.from_crs(own, "EPSG:4326", always_xy=True).transform(x, y)
            chosen = resolve_crs("auto", lat, lon)
        else:
            chosen = resolve_crs(crs)
    except ZedmapError as exc:
        raise ZedmapError(f"ground control: {exc}", gcp.path) from None
    xyz = np.array(list(gcp.to_crs(crs_string(chosen)).values()), dtype=float).mean(axis=0)
    return LocalFrame(crs=crs_string(chosen), origin=rounded_origin(xyz), georeferenced=True, metric=True)
