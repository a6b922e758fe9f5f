"""Drawing on the world's rasters: polygons, building boxes, tree crowns, markers.

A :class:`Canvas` holds the rasters being drawn (heights in metres, material
codes, object ids) and the object table; the functions here raise columns
and paint materials there, in CRS metres. :class:`Occupancy` is the 1 m
mask of reserved ground that keeps the objects of the layout apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from ..products.grid import Grid
from . import materials as M  # noqa: N812 - material constants read like enums
from .objects import Building, Tree
from .texture import fbm_patch

#: Wall colours (8-bit RGB) a building draws from.
WALLS = np.array(
    [(214, 208, 196), (196, 186, 170), (226, 220, 205), (180, 168, 150), (205, 190, 160),
     (170, 172, 175), (188, 140, 110)],
    dtype=float,
)
#: Colour tints of tiled and of metal roofs.
TILE_TINTS = np.array([(1.0, 1.0, 1.0), (0.75, 0.85, 0.95), (0.5, 0.55, 0.7), (1.1, 0.9, 0.8)])
METAL_TINTS = np.array([(1.0, 1.0, 1.0), (0.7, 1.0, 0.85), (1.2, 0.75, 0.65), (0.6, 0.65, 0.75)])


@dataclass
class Canvas:
    """The rasters of the world being drawn (all ``grid.shape``) and its object table.

    ``heights`` float32 metres above sea level, ``material`` uint8 codes of
    :mod:`.materials`, ``obj`` uint16 object ids (0 none), ``objrows`` one
    row of ``M.OBJ_COLUMNS`` per object (row 0 = none).
    """

    grid: Grid
    heights: np.ndarray
    material: np.ndarray
    obj: np.ndarray
    objrows: list[np.ndarray]

    def new_obj(self, kind: int, cx: float, cy: float, angle_deg: float = 0.0, hu: float = 0.0,
                hv: float = 0.0) -> int:
        """Add an object-table row (centre relative to the grid's north-west corner) and return its id."""
        row = np.zeros(M.OBJ_COLUMNS)
        a = math.radians(angle_deg)
        row[M.OBJ_KIND] = kind
        row[M.OBJ_CX] = cx - self.grid.x0
        row[M.OBJ_CY] = cy - self.grid.y1
        row[M.OBJ_COS] = math.cos(a)
        row[M.OBJ_SIN] = math.sin(a)
        row[M.OBJ_HU] = hu
        row[M.OBJ_HV] = hv
        row[M.OBJ_TINT : M.OBJ_TINT + 3] = 1.0
        self.objrows.append(row)
        if len(self.objrows) > 65535:
            raise ValueError("too many scene objects for a uint16 id raster")
        return len(self.objrows) - 1


# --------------------------------------------------------------------------
# Polygons
# --------------------------------------------------------------------------
def _poly_pixels(grid: Grid, pts: np.ndarray) -> np.ndarray:
    """Polygon (N, 2) in CRS metres to cv2 fixed-point pixel coordinates (shift 4)."""
    px = grid.to_pixels(pts[:, 0], pts[:, 1])
    return np.round(px * 16.0).astype(np.int32).reshape(-1, 1, 2)


def fill(grid: Grid, arr: np.ndarray, pts: np.ndarray, value: int) -> None:
    """Set the cells of ``arr`` (on ``grid``) whose centre is in the polygon ``pts`` to ``value``."""
    cv2.fillPoly(arr, [_poly_pixels(grid, pts)], int(value), lineType=cv2.LINE_8, shift=4)


def rect(cx: float, cy: float, angle: float, half_u: float, half_v: float) -> np.ndarray:
    """(4, 2) corners of a rectangle centred on (cx, cy), its u axis ``angle`` degrees from east."""
    a = math.radians(angle)
    u = np.array([math.cos(a), math.sin(a)])
    v = np.array([-math.sin(a), math.cos(a)])
    c = np.array([cx, cy])
    return np.array([c + half_u * u + half_v * v, c - half_u * u + half_v * v,
                     c - half_u * u - half_v * v, c + half_u * u - half_v * v])


def segment_rect(p0: np.ndarray, p1: np.ndarray, half_width: float) -> np.ndarray:
    """(4, 2) corners of the band ``half_width`` metres either side of the segment p0-p1."""
    d = p1 - p0
    n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    return np.array([p0 + half_width * n, p1 + half_width * n, p1 - half_width * n, p0 - half_width * n])


def left_normal(d: np.ndarray) -> np.ndarray:
    """Unit normal (left) of a 2D direction."""
    return np.array([-d[1], d[0]])


def poly_window(grid: Grid, poly: np.ndarray) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1) of the cells the bounding box of a polygon overlaps."""
    return grid.window(poly[:, 0].min(), poly[:, 1].min(), poly[:, 0].max(), poly[:, 1].max())


def poly_mask(
    grid: Grid, poly: np.ndarray
) -> tuple[int, int, int, int, np.ndarray | None]:
    """Window (r0, r1, c0, c1) of a polygon and its boolean mask there (None if empty)."""
    r0, r1, c0, c1 = poly_window(grid, poly)
    if r1 <= r0 or c1 <= c0:
        return r0, r1, c0, c1, None
    mask = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
    fill(grid.sub(r0, r1, c0, c1), mask, poly, 1)
    m = mask.astype(bool)
    return r0, r1, c0, c1, (m if m.any() else None)


class Occupancy:
    """A 1 m boolean grid of reserved ground (roads, buildings, water, markers...)."""

    def __init__(self, grid: Grid, res: float = 1.0) -> None:
        self.grid = grid
        self.res = res
        xmin, ymin, xmax, ymax = grid.bounds
        self.x0, self.y1 = xmin, ymax
        self.cols = int(math.ceil((xmax - xmin) / res))
        self.rows = int(math.ceil((ymax - ymin) / res))
        self.mask = np.zeros((self.rows, self.cols), dtype=np.uint8)

    def _px(self, pts: np.ndarray) -> np.ndarray:
        px = np.column_stack([(pts[:, 0] - self.x0) / self.res - 0.5, (self.y1 - pts[:, 1]) / self.res - 0.5])
        return np.round(px * 16.0).astype(np.int32).reshape(-1, 1, 2)

    def add_poly(self, pts: np.ndarray) -> None:
        cv2.fillPoly(self.mask, [self._px(pts)], 1, lineType=cv2.LINE_8, shift=4)

    def add_disc(self, x: float, y: float, radius: float) -> None:
        c = ((x - self.x0) / self.res - 0.5, (self.y1 - y) / self.res - 0.5)
        cv2.circle(self.mask, (int(round(c[0] * 16)), int(round(c[1] * 16))),
                   int(round(radius / self.res * 16)), 1, -1, cv2.LINE_8, 4)

    def free(self, pts: np.ndarray) -> bool:
        """True if the polygon touches no reserved cell and lies inside the grid."""
        tmp = np.zeros_like(self.mask)
        cv2.fillPoly(tmp, [self._px(pts)], 1, lineType=cv2.LINE_8, shift=4)
        inside = tmp.sum()
        if inside == 0:
            return False
        xmin, ymin, xmax, ymax = self.grid.bounds
        if (pts[:, 0].min() < xmin or pts[:, 0].max() > xmax or
                pts[:, 1].min() < ymin or pts[:, 1].max() > ymax):
            return False
        return not bool((tmp & self.mask).any())

    def distance(self) -> np.ndarray:
        """Distance (m) from each occupancy cell to the nearest reserved one."""
        return ndimage.distance_transform_edt(self.mask == 0) * self.res

    def index(self, x: float, y: float) -> tuple[int, int]:
        c = int(np.clip((x - self.x0) / self.res, 0, self.cols - 1))
        r = int(np.clip((self.y1 - y) / self.res, 0, self.rows - 1))
        return r, c


# --------------------------------------------------------------------------
# Colours and noise
# --------------------------------------------------------------------------
def jitter_tint(rng: np.random.Generator, amount: float) -> np.ndarray:
    """An RGB tint around 1 (normal jitter of ``amount``, clipped to 0.5..1.5)."""
    return np.clip(1.0 + rng.normal(0, amount, 3), 0.5, 1.5)


def tree_tint(rng: np.random.Generator) -> np.ndarray:
    base = np.array([1.0, 1.0, 1.0]) * rng.uniform(0.8, 1.2)
    base[0] *= rng.uniform(0.8, 1.3)
    base[2] *= rng.uniform(0.8, 1.2)
    return base


def smooth_field(grid: Grid, res: float, wl_max: float, wl_min: float, gain: float,
                 seed: int) -> np.ndarray:
    """fBm noise computed on a ~``res`` metre grid and bilinearly upsampled to the grid."""
    wc = max(2, int(math.ceil(grid.cols * grid.cell / res)))
    hc = max(2, int(math.ceil(grid.rows * grid.cell / res)))
    sx = grid.cols * grid.cell / wc
    coarse = fbm_patch(grid.x0, grid.y1, sx, hc, wc, wl_max, wl_min, gain, seed)
    return cv2.resize(coarse, (grid.cols, grid.rows), interpolation=cv2.INTER_LINEAR)


# --------------------------------------------------------------------------
# Objects
# --------------------------------------------------------------------------
def _local_uv(grid: Grid, r0: int, r1: int, c0: int, c1: int, cx: float, cy: float,
              angle_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cell centres of a window in an object's frame (u along ``angle_deg``, v left of it;
    metres from (cx, cy)), and their eastings and northings."""
    xs = grid.xs(c0, c1)[None, :]
    ys = grid.ys(r0, r1)[:, None]
    a = math.radians(angle_deg)
    ca, sa = math.cos(a), math.sin(a)
    dx, dy = xs - cx, ys - cy
    return dx * ca + dy * sa, -dx * sa + dy * ca, np.broadcast_to(xs, (r1 - r0, c1 - c0)), \
        np.broadcast_to(ys, (r1 - r0, c1 - c0))


def paving(cv: Canvas, b: Building) -> None:
    """Paved ring around a building's foot (where the ground is open)."""
    grid = cv.grid
    ring = 1.2
    poly = b.corners(ring)
    r0, r1, c0, c1 = poly_window(grid, poly)
    if r1 <= r0 or c1 <= c0:
        return
    u, v, _, _ = _local_uv(grid, r0, r1, c0, c1, b.cx, b.cy, b.angle_deg)
    inside = (np.abs(u) <= b.half_u + ring) & (np.abs(v) <= b.half_v + ring)
    msub = cv.material[r0:r1, c0:c1]
    win = inside & np.isin(msub, (*M.GROUND_MATERIALS, M.FIELD))
    msub[win] = M.PAVING
    cv.obj[r0:r1, c0:c1][win] = b.id if b.parent is None else b.parent


def draw_box(cv: Canvas, b: Building) -> None:
    """Raise a building's columns to its roof and record it in the object table."""
    grid = cv.grid
    r0, r1, c0, c1 = poly_window(grid, b.corners())
    if r1 <= r0 or c1 <= c0:
        return
    u, v, xs, ys = _local_uv(grid, r0, r1, c0, c1, b.cx, b.cy, b.angle_deg)
    inside = (np.abs(u) <= b.half_u) & (np.abs(v) <= b.half_v)
    roof = b.roof_height(xs, ys).astype(np.float32)
    hsub = cv.heights[r0:r1, c0:c1]
    hsub[inside] = np.maximum(hsub[inside], roof[inside])
    cv.material[r0:r1, c0:c1][inside] = b.material
    cv.obj[r0:r1, c0:c1][inside] = b.id
    row = cv.objrows[b.id]
    row[M.OBJ_KIND] = M.KIND_BUILDING if b.kind in ("building", "annex") else M.KIND_BOX
    row[M.OBJ_BASE] = b.base_z
    row[M.OBJ_EAVE] = b.eave
    row[M.OBJ_RIDGE] = b.ridge
    row[M.OBJ_TINT : M.OBJ_TINT + 3] = b.tint
    row[M.OBJ_WALL : M.OBJ_WALL + 3] = b.wall
    row[M.OBJ_ROOF] = 1.0 if b.roof == "gabled" else 0.0


def rooftop_box(cv: Canvas, buildings: list[Building], b: Building, rng: np.random.Generator,
                spots: list[tuple[float, float, float]], kind: str) -> None:
    """A rooftop unit (``kind="unit"``, on a flat roof) or a chimney (on a gabled one) on
    building ``b``, kept clear of the roof's marker ``spots`` (x, y, size; metres)."""
    u_ax, v_ax = b.axes
    if kind == "unit":
        hu, hv = rng.uniform(0.5, 1.3), rng.uniform(0.5, 1.0)
        lu = rng.uniform(-(b.half_u - hu - 0.8), b.half_u - hu - 0.8)
        lv = rng.uniform(-(b.half_v - hv - 0.8), b.half_v - hv - 0.8)
        base = b.top_z
        top = float(rng.uniform(0.6, 1.5))
        mat = M.ROOF_UNIT
        wall = (172.0, 175.0, 180.0)
    else:
        hu = hv = float(rng.uniform(0.3, 0.45))
        lu = rng.uniform(-(b.half_u - 1.5), b.half_u - 1.5)
        lv = rng.uniform(-0.3, 0.3) * b.half_v
        frac = 1.0 - abs(lv) / b.half_v
        base = b.base_z + b.eave + (b.ridge - b.eave) * frac - 0.3
        top = 1.2
        mat = M.CHIMNEY
        wall = (150.0, 72.0, 56.0)
    cx, cy = np.array([b.cx, b.cy]) + lu * u_ax + lv * v_ax
    if any(math.hypot(cx - sx, cy - sy) < ss + max(hu, hv) * 1.5 + 0.8 for sx, sy, ss in spots):
        return
    oid = cv.new_obj(M.KIND_BOX, float(cx), float(cy), b.angle_deg, hu, hv)
    box = Building(oid, kind, float(cx), float(cy), b.angle_deg, hu, hv, float(base), top, top,
                   "flat", mat, (1.0, 1.0, 1.0), wall, b.id)
    draw_box(cv, box)
    buildings.append(box)
    spots.append((float(cx), float(cy), max(hu, hv)))


def draw_tree(cv: Canvas, t: Tree, seed: int) -> None:
    """Raise a tree's crown (round or conical, with fBm bumps) over the ground, not over
    buildings or markers."""
    grid = cv.grid
    r0, r1, c0, c1 = grid.window(t.x - t.radius, t.y - t.radius, t.x + t.radius, t.y + t.radius)
    if r1 <= r0 or c1 <= c0:
        return
    xs = grid.xs(c0, c1)[None, :]
    ys = grid.ys(r0, r1)[:, None]
    rho = np.hypot(xs - t.x, ys - t.y) / t.radius
    crown_depth = (t.top_z - t.ground_z) * (0.85 if t.conical else 0.6)
    bumps = fbm_patch(grid.x0 + c0 * grid.cell, grid.y1 - r0 * grid.cell, grid.cell, r1 - r0,
                      c1 - c0, 1.0, 0.3, 0.6, seed)
    with np.errstate(invalid="ignore"):
        if t.conical:
            prof = 1.0 - rho
        else:
            prof = np.sqrt(np.clip(1.0 - rho * rho, 0.0, 1.0)) ** 0.7
    edge = rho < (1.0 + 0.12 * bumps)
    z = (t.top_z - crown_depth * (1.0 - prof) + 0.35 * bumps).astype(np.float32)
    hsub = cv.heights[r0:r1, c0:c1]
    msub = cv.material[r0:r1, c0:c1]
    ok = edge & (z > hsub) & ~np.isin(msub, (*M.BUILDING_MATERIALS, M.MARKER_BLACK, M.MARKER_WHITE))
    hsub[ok] = z[ok]
    msub[ok] = M.TREE
    cv.obj[r0:r1, c0:c1][ok] = t.id


def draw_marker(cv: Canvas, mx: float, my: float, size: float, angle_deg: float) -> float:
    """Paint a 2x2 checker target centred on (mx, my); returns the surface elevation there."""
    grid = cv.grid
    h = size / 2.0
    reach = h * math.sqrt(2.0)
    r0, r1, c0, c1 = grid.window(mx - reach, my - reach, mx + reach, my + reach)
    u, v, _, _ = _local_uv(grid, r0, r1, c0, c1, mx, my, angle_deg)
    inside = (np.abs(u) <= h) & (np.abs(v) <= h)
    black = (u * v) > 0
    msub = cv.material[r0:r1, c0:c1]
    msub[inside & black] = M.MARKER_BLACK
    msub[inside & ~black] = M.MARKER_WHITE
    r, c = grid.cell_of(mx, my)
    return float(cv.heights[r, c])
