"""The objects of the simulated world: buildings (and their annexes, rooftop units and
chimneys), trees and checker markers, in CRS metres, with their JSON form."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import materials as M  # noqa: N812 - material constants read like enums


@dataclass
class Building:
    """A box with a flat or gabled roof (also used for annexes, rooftop units, chimneys).

    ``cx, cy`` centre (CRS m); the u axis ``(cos a, sin a)`` with ``a =
    angle_deg`` counter-clockwise from east runs along the ridge; ``half_u``,
    ``half_v`` half sizes (m); ``base_z`` the elevation of its foot (m);
    ``eave`` and ``ridge`` heights above ``base_z`` (m, equal for a flat roof).
    """

    id: int
    kind: str  # "building", "annex", "unit", "chimney"
    cx: float
    cy: float
    angle_deg: float
    half_u: float
    half_v: float
    base_z: float
    eave: float
    ridge: float
    roof: str  # "flat" or "gabled"
    material: int
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    wall: tuple[float, float, float] = (200.0, 196.0, 186.0)
    parent: int | None = None

    @property
    def top_z(self) -> float:
        """Highest point of the roof (m above sea level)."""
        return self.base_z + self.ridge

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        a = math.radians(self.angle_deg)
        return np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])

    def corners(self, grow: float = 0.0) -> np.ndarray:
        """(4, 2) footprint corners (CRS m), grown by ``grow`` metres on every side."""
        u, v = self.axes
        hu, hv = self.half_u + grow, self.half_v + grow
        c = np.array([self.cx, self.cy])
        return np.array([c + hu * u + hv * v, c - hu * u + hv * v, c - hu * u - hv * v, c + hu * u - hv * v])

    def roof_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Roof elevation (m) at points inside the footprint."""
        _u, v = self.axes
        dv = np.abs((x - self.cx) * v[0] + (y - self.cy) * v[1])
        if self.roof == "gabled":
            frac = np.clip(1.0 - dv / self.half_v, 0.0, 1.0)
            return self.base_z + self.eave + (self.ridge - self.eave) * frac
        return np.full(np.shape(x), self.base_z + self.ridge)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "center": [self.cx, self.cy],
            "angle_deg": self.angle_deg,
            "size": [2 * self.half_u, 2 * self.half_v],
            "base_z": self.base_z,
            "eave_height": self.eave,
            "height": self.ridge,
            "top_z": self.top_z,
            "roof": self.roof,
            "material": M.NAMES[self.material],
            "parent": self.parent,
        }


@dataclass
class Tree:
    """A tree: trunk at (x, y) (CRS m), crown ``radius`` (m), ``top_z`` (m), round or conical."""

    id: int
    x: float
    y: float
    radius: float
    ground_z: float
    top_z: float
    conical: bool


@dataclass
class Marker:
    """A square checker target painted on a surface.

    ``x, y, z`` is its centre (CRS m), the corner where the four quadrants
    meet; ``size`` its side (m); ``angle_deg`` its rotation (counter-clockwise
    from east); ``surface`` ``"ground"`` or ``"roof"``.
    """

    id: str
    x: float
    y: float
    z: float
    size: float
    angle_deg: float
    surface: str
    building: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "x": self.x,
            "y": self.y,
            "z": self.z,
            "size": self.size,
            "angle_deg": self.angle_deg,
            "surface": self.surface,
            "building": self.building,
        }
