"""The simulated world: a 2.5D height field of flat-topped columns with its materials.

The world is a north-up :class:`~zedmap_gis.products.grid.Grid` of square
columns in the projected CRS (metres): cell (r, c) covers easting
``[x0 + c cell, x0 + (c + 1) cell]`` and northing ``[y1 - (r + 1) cell,
y1 - r cell]`` (``x0`` the west, ``y1`` the north edge) and is a flat-topped
column of height ``heights[r, c]`` (metres above sea level). Buildings are
such columns too, so their walls are exactly vertical; a gabled roof is
sampled at the cell centres. The true DSM (maximum height in each cell) is
therefore exactly ``heights``, and the true ortho is the albedo of the
column tops. :func:`~zedmap_gis.simulate.layout.generate_scene` builds it.
With ``far`` set, rays leaving the grid hit the bare ground continued beyond
it (:mod:`.terrain`); otherwise they miss (sky).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..products.grid import Grid
from . import materials as M  # noqa: N812 - material constants read like enums
from .objects import Building, Marker, Tree
from .texture import LATTICE, compose_albedo


@dataclass
class Scene:
    """The generated world (see the module docstring for the conventions)."""

    grid: Grid
    crs: str
    heights: np.ndarray  # (rows, cols) float32, m above sea level
    material: np.ndarray  # (rows, cols) uint8
    obj: np.ndarray  # (rows, cols) uint16
    objtab: np.ndarray  # (n_objects + 1, OBJ_COLUMNS) float64
    albedo: np.ndarray | None = None  # (rows, cols, 3) uint8, shaded
    buildings: list[Building] = field(default_factory=list)
    trees: list[Tree] = field(default_factory=list)
    markers: list[Marker] = field(default_factory=list)
    takeoff: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sun: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    seed: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    far: np.ndarray | None = None  # packed ground function beyond the grid (terrain.TerrainField.pack)
    terrain: Any = None  # the ground's terrain.TerrainField, when the layout made the scene
    _mips: Any = None
    _bmax: Any = None
    _zrange: Any = None

    def height_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Height (m) of the column containing each point."""
        r, c = self.grid.cell_of(x, y)
        return self.heights[r, c].astype(np.float64)

    def material_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        r, c = self.grid.cell_of(x, y)
        return self.material[r, c]

    @property
    def z_range(self) -> tuple[float, float]:
        """(lowest, highest) column top (m). Cached, like the ray caster's block maxima and
        the mip pyramid: the rasters must not change once a frame has been rendered."""
        if self._zrange is None:
            self._zrange = (float(self.heights.min()), float(self.heights.max()))
        return self._zrange

    def shade_albedo(self) -> np.ndarray:
        """Compute (once) and return the shaded albedo (rows, cols, 3) uint8."""
        if self.albedo is None:
            out = np.empty((self.grid.rows, self.grid.cols, 3), dtype=np.uint8)
            compose_albedo(
                self.heights,
                self.material,
                self.obj,
                self.objtab,
                M.PALETTE,
                float(self.grid.cell),
                int(self.seed % 1000003),
                np.asarray(self.sun, dtype=np.float64),
                LATTICE,
                out,
            )
            self.albedo = out
        return self.albedo

    def block_max(self) -> np.ndarray:
        """Maximum height of every tile of the ray caster's blocks (computed once)."""
        if self._bmax is None:
            from .render import BLOCK, block_max

            self._bmax = block_max(self.heights, BLOCK)
        return self._bmax

    def mips(self) -> tuple[np.ndarray, np.ndarray]:
        """Mip pyramid of the albedo packed for the renderer.

        Returns ``(texels, meta)``: all levels' RGB texels in one flat uint8
        array and ``meta`` (levels, 3) int64 rows ``(offset, rows, cols)``;
        level k has cells of ``cell * 2**k``.
        """
        if self._mips is None:
            level = self.shade_albedo()
            levels = [level]
            while min(level.shape[:2]) > 8 and len(levels) < 10:
                h, w = level.shape[:2]
                level = cv2.resize(
                    level, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA
                )
                levels.append(level)
            sizes = [lv.size for lv in levels]
            texels = np.empty(int(sum(sizes)), dtype=np.uint8)
            meta = np.zeros((len(levels), 3), dtype=np.int64)
            off = 0
            for i, lv in enumerate(levels):
                texels[off : off + lv.size] = lv.reshape(-1)
                meta[i] = (off, lv.shape[0], lv.shape[1])
                off += lv.size
            self._mips = (texels, meta)
        return self._mips
