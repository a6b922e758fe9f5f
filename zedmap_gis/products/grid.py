"""The one raster grid of zedmap: north-up, square cells, metres.

Used by the products (DSM, ortho, previews: CRS metres), the simulator's
world (CRS metres) and the DSM metrics. Edges: ``x0`` is the west edge and
``y1`` the north edge of the grid, so ``(x0, y1)`` is the top-left corner of
cell (0, 0); rows run north to south, columns west to east; the south and
east edges are in :attr:`Grid.bounds` ``(x0, y0, x1, y1)``. Cell (r, c)
covers easting ``[x0 + c cell, x0 + (c + 1) cell]`` and northing
``[y1 - (r + 1) cell, y1 - r cell]``; its centre is half a cell inside.
The coordinates are those of whatever frame the grid is built in (a
projected CRS for products and simulator; points are moved between the CRS
and the local project frame with the :class:`~zedmap_gis.model.LocalFrame`
origin). Product grids have their edges on multiples of the cell size in the
CRS (:meth:`Grid.around`), so grids of different runs line up. All
arithmetic is float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from affine import Affine

#: Largest grid built without coarsening (cells); larger requests are coarsened.
MAX_CELLS = 200_000_000


def nice_cell(cell: float) -> float:
    """Round a cell size (metres) to two significant digits (0.3417 -> 0.34)."""
    if not math.isfinite(cell) or cell <= 0:
        raise ValueError(f"bad cell size {cell!r}")
    e = math.floor(math.log10(cell)) - 1
    return round(round(cell / 10.0**e) * 10.0**e, 12)


@dataclass(frozen=True)
class Grid:
    """``rows`` x ``cols`` square cells of ``cell`` metres; ``x0`` the west and ``y1`` the
    north edge (metres in the grid's frame; see the module docstring)."""

    x0: float
    y1: float
    cell: float
    rows: int
    cols: int

    @classmethod
    def from_transform(cls, transform: Affine, shape: tuple[int, ...]) -> Grid:
        """The grid of a north-up affine ``transform`` (square cells) and a raster ``shape``
        (``(..., rows, cols)``)."""
        return cls(x0=transform.c, y1=transform.f, cell=transform.a, rows=int(shape[-2]), cols=int(shape[-1]))

    @classmethod
    def around(cls, xy_crs: np.ndarray, cell: float, pad_cells: int = 1) -> Grid:
        """The aligned grid covering CRS points (N, 2+) plus ``pad_cells`` cells each side."""
        xy = np.asarray(xy_crs, dtype=np.float64)
        if len(xy) == 0:
            raise ValueError("no points to build a grid around")
        lo, hi = xy[:, :2].min(axis=0), xy[:, :2].max(axis=0)
        x0 = (math.floor(lo[0] / cell) - pad_cells) * cell
        y0 = (math.floor(lo[1] / cell) - pad_cells) * cell
        x1 = (math.floor(hi[0] / cell) + 1 + pad_cells) * cell
        y1 = (math.floor(hi[1] / cell) + 1 + pad_cells) * cell
        cols = max(1, int(round((x1 - x0) / cell)))
        rows = max(1, int(round((y1 - y0) / cell)))
        return cls(x0=float(x0), y1=float(y1), cell=float(cell), rows=rows, cols=cols)

    @property
    def transform(self) -> Affine:
        """Affine from (col, row) pixel corners to metres (rasterio convention)."""
        return Affine(self.cell, 0.0, self.x0, 0.0, -self.cell, self.y1)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) edges in metres."""
        return (self.x0, self.y1 - self.rows * self.cell, self.x0 + self.cols * self.cell, self.y1)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def xs(self, c0: int = 0, c1: int | None = None) -> np.ndarray:
        """Eastings of the cell centres of columns ``c0:c1`` (metres, float64)."""
        c1 = self.cols if c1 is None else c1
        return self.x0 + (np.arange(c0, c1, dtype=np.float64) + 0.5) * self.cell

    def ys(self, r0: int = 0, r1: int | None = None) -> np.ndarray:
        """Northings of the cell centres of rows ``r0:r1`` (metres, float64)."""
        r1 = self.rows if r1 is None else r1
        return self.y1 - (np.arange(r0, r1, dtype=np.float64) + 0.5) * self.cell

    def centres(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """x (cols) and y (rows) of the cell centres of rows r0:r1, cols c0:c1 (1-D each)."""
        return self.xs(c0, c1), self.ys(r0, r1)

    def index(self, xy_crs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) of points (N, 2+); row/col are clipped where outside."""
        xy = np.asarray(xy_crs, dtype=np.float64)
        col = np.floor((xy[:, 0] - self.x0) / self.cell).astype(np.int64)
        row = np.floor((self.y1 - xy[:, 1]) / self.cell).astype(np.int64)
        inside = (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)
        return np.clip(row, 0, self.rows - 1), np.clip(col, 0, self.cols - 1), inside

    def cell_of(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the cells containing points (x, y) (scalars or arrays), clipped to the grid."""
        c = np.floor((np.asarray(x, dtype=float) - self.x0) / self.cell).astype(np.int64)
        r = np.floor((self.y1 - np.asarray(y, dtype=float)) / self.cell).astype(np.int64)
        return np.clip(r, 0, self.rows - 1), np.clip(c, 0, self.cols - 1)

    def window(self, xmin: float, ymin: float, xmax: float, ymax: float) -> tuple[int, int, int, int]:
        """(r0, r1, c0, c1) of the cells a box overlaps with some area, clipped (may be empty)."""
        c0 = max(0, int(math.floor((xmin - self.x0) / self.cell)))
        c1 = min(self.cols, int(math.ceil((xmax - self.x0) / self.cell)))
        r0 = max(0, int(math.floor((self.y1 - ymax) / self.cell)))
        r1 = min(self.rows, int(math.ceil((self.y1 - ymin) / self.cell)))
        return r0, r1, c0, c1

    def window_of(self, xmin: float, ymin: float, xmax: float, ymax: float, pad: int = 1) -> tuple[int, int, int, int]:
        """(r0, r1, c0, c1) of the cells a box touches (its edges included) plus ``pad`` cells
        each side, clipped to the grid (may be empty)."""
        c0 = max(0, int(math.floor((xmin - self.x0) / self.cell)) - pad)
        c1 = min(self.cols, int(math.floor((xmax - self.x0) / self.cell)) + 1 + pad)
        r0 = max(0, int(math.floor((self.y1 - ymax) / self.cell)) - pad)
        r1 = min(self.rows, int(math.floor((self.y1 - ymin) / self.cell)) + 1 + pad)
        return r0, max(r0, r1), c0, max(c0, c1)

    def sub(self, r0: int, r1: int, c0: int, c1: int) -> Grid:
        """The grid of cells ``[r0:r1, c0:c1]`` (same lattice)."""
        return Grid(self.x0 + c0 * self.cell, self.y1 - r0 * self.cell, self.cell, r1 - r0, c1 - c0)

    def to_pixels(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Points to OpenCV pixel coordinates of the grid (N, 2): the centre of cell (0, 0) at (0, 0)."""
        return np.column_stack(
            [(np.asarray(x) - self.x0) / self.cell - 0.5, (self.y1 - np.asarray(y)) / self.cell - 0.5]
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "cell_m": self.cell,
            "rows": self.rows,
            "cols": self.cols,
            "x0": self.x0,
            "y1": self.y1,
            "bounds": list(self.bounds),
            "transform": list(self.transform)[:6],
        }
