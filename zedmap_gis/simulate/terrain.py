"""The simulated ground: rolling terrain plus large-scale relief, one analytic height function.

The bare ground's elevation (m above sea level) is a closed-form function of
position: the rolling terrain (a sum of ten random sinusoids, wavelengths 35
to 400 m, ``terrain_relief_m`` peak to peak over the scene) plus, when
``relief_m`` is set, a regional slope and broad Gaussian hills and hollows
(``relief_m`` peak to peak over the flight area). The layout samples it on a
2 m grid and upsamples that cubically onto the scene's cells; the renderer
evaluates it exactly beyond the scene's grid, where the banked frames of a
fixed-wing flight look (the *far ground*: bare ground, no objects, exact depth).
The relief is added to the scene's cells exactly (its curvature would make the
cubic upsampling centimetres off); the rolling part, as before the relief
existed, through the 2 m samples.

Coordinates: ``X, Y`` are CRS metres minus the centre of the 2 m sampling
grid (``origin``); the packed form for the numba kernels is read with grid-local
metres (easting minus the grid's west edge, northing minus its north edge).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from ..products.grid import Grid
from . import materials as M  # noqa: N812 - material constants read like enums
from .params import SimParams
from .texture import fbm, lambert, surface_colour

#: Spacing (m) of the grid the terrain function is sampled on before the cubic upsampling.
COARSE_M = 2.0
#: Number of Gaussian hills and hollows of the large-scale relief.
HILLS = 3
#: Length of the packed header (see :meth:`TerrainField.pack`).
HEADER = 16
#: Ground-cover noise of the open ground (wavelengths 60 to 4 m, gain 0.55; layout's _ground_cover).
COVER_NOISE = (60.0, 4.0, 0.55)
#: Ground-cover thresholds: meadow above, bare soil below (layout's _ground_cover).
MEADOW_ABOVE, SOIL_BELOW = 0.22, -0.38


@dataclass
class TerrainField:
    """The ground elevation as a function (see the module docstring); lengths in metres.

    Rolling part: ``base + roll * ((sum_k wl_k cos(2 pi / wl_k (X cos th_k + Y sin th_k) + ph_k)
    - fmin) / fnorm - 0.5)`` with ``waves`` rows ``(wl, th, ph)``. Relief part:
    ``c + gx X + gy Y + sum_j A_j exp(-((X - cx_j)^2 + (Y - cy_j)^2) / (2 s_j^2))`` with
    ``hills`` rows ``(A, cx, cy, s)``.
    """

    origin: tuple[float, float]
    base: float
    roll: float
    fmin: float
    fnorm: float
    waves: np.ndarray
    plane: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hills: np.ndarray | None = None

    def rolling(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Rolling part at origin-relative metres (the same operations as the 2 m samples)."""
        f = np.zeros(np.broadcast(X, Y).shape)
        for wl, th, ph in self.waves:
            f += wl * np.cos(2 * math.pi / wl * (X * math.cos(th) + Y * math.sin(th)) + ph)
        f -= self.fmin
        f /= self.fnorm
        return self.base + self.roll * (f - 0.5)

    def relief(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Large-scale relief (m, around 0) at origin-relative metres."""
        c, gx, gy = self.plane
        z = c + gx * np.asarray(X, dtype=float) + gy * np.asarray(Y, dtype=float)
        if self.hills is not None:
            for a, cx, cy, s in self.hills:
                z = z + a * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2.0 * s * s))
        return z

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Bare-ground elevation (m) at CRS points (x, y)."""
        X = np.asarray(x, dtype=float) - self.origin[0]
        Y = np.asarray(y, dtype=float) - self.origin[1]
        return self.rolling(X, Y) + self.relief(X, Y)

    def slope_bound(self) -> float:
        """An upper bound of the ground's gradient (m/m), for the far ground's ray march."""
        bound = abs(self.roll) / self.fnorm * 2.0 * math.pi * len(self.waves)
        bound += math.hypot(self.plane[1], self.plane[2])
        if self.hills is not None:
            bound += float(np.sum(np.abs(self.hills[:, 0]) / self.hills[:, 3])) * math.exp(-0.5)
        return bound

    def pack(self, grid: Grid, cover_seed: int) -> np.ndarray:
        """The function as one float64 array for :func:`far_hit` and :func:`far_colour`.

        Header: wave count, hill count, base, roll, fmin, fnorm, the grid's west and
        north edges minus the origin, plane (c, gx, gy), slope bound, the grid's west
        and north edges (CRS), the ground-cover seed, 0; then waves (wl, kx, ky, ph)
        and hills (A, cx, cy, 1 / (2 s^2)).
        """
        hills = self.hills if self.hills is not None else np.zeros((0, 4))
        head = np.zeros(HEADER)
        head[:14] = (len(self.waves), len(hills), self.base, self.roll, self.fmin, self.fnorm,
                     grid.x0 - self.origin[0], grid.y1 - self.origin[1], *self.plane,
                     self.slope_bound(), grid.x0, grid.y1)
        head[14] = float(cover_seed)
        waves = np.array([(wl, 2 * math.pi / wl * math.cos(th), 2 * math.pi / wl * math.sin(th), ph)
                          for wl, th, ph in self.waves]).reshape(-1, 4)
        hl = np.array([(a, cx, cy, 1.0 / (2.0 * s * s)) for a, cx, cy, s in hills]).reshape(-1, 4)
        return np.concatenate([head, waves.ravel(), hl.ravel()])


def make_terrain(
    grid: Grid, p: SimParams, rng: np.random.Generator, inner: tuple[float, float, float, float],
    relief_rng: np.random.Generator,
) -> tuple[np.ndarray, TerrainField]:
    """The ground's heights on ``grid`` (rows, cols) float32 and its function.

    The rolling part draws from ``rng`` (ten draws of three numbers, the
    layout's first); the relief from ``relief_rng``, and only when
    ``p.relief_m > 0``, so that a flight without relief is unchanged.
    """
    wc = max(4, int(math.ceil(grid.cols * grid.cell / COARSE_M)))
    hc = max(4, int(math.ceil(grid.rows * grid.cell / COARSE_M)))
    sx = grid.cols * grid.cell / wc
    sy = grid.rows * grid.cell / hc
    xc = grid.x0 + (np.arange(wc) + 0.5) * sx
    yc = grid.y1 - (np.arange(hc) + 0.5) * sy
    origin = (float(xc.mean()), float(yc.mean()))
    X, Y = np.meshgrid(xc - xc.mean(), yc - yc.mean())
    f = np.zeros_like(X)
    waves = []
    for _ in range(10):
        wl = math.exp(rng.uniform(math.log(35.0), math.log(400.0)))
        th = rng.uniform(0, 2 * math.pi)
        ph = rng.uniform(0, 2 * math.pi)
        waves.append((wl, th, ph))
        f += wl * np.cos(2 * math.pi / wl * (X * math.cos(th) + Y * math.sin(th)) + ph)
    fmin = float(f.min())
    f -= f.min()
    fnorm = max(float(f.max()), 1e-9)
    f /= max(f.max(), 1e-9)
    field = TerrainField(origin, float(p.base_elevation_m), float(p.terrain_relief_m), fmin, fnorm,
                         np.array(waves))
    z = (p.base_elevation_m + p.terrain_relief_m * (f - 0.5)).astype(np.float32)
    heights = cv2.resize(z, (grid.cols, grid.rows), interpolation=cv2.INTER_CUBIC)
    if p.relief_m > 0:
        field.plane, field.hills = _relief(p, relief_rng, inner, origin)
        _add_relief(heights, grid.x0 - origin[0], grid.y1 - origin[1], float(grid.cell),
                    np.array(field.plane), field.hills)
    return heights, field


@njit(parallel=True, cache=True, error_model="numpy")
def _add_relief(heights, ox, oy, cell, plane, hills):
    """Add the relief (plane (c, gx, gy), hills rows (A, cx, cy, s)) at every cell centre;
    ``ox, oy`` the grid's west and north edges relative to the function's origin (m)."""
    rows, cols = heights.shape
    for r in prange(rows):
        Y = oy - (r + 0.5) * cell
        for c in range(cols):
            X = ox + (c + 0.5) * cell
            z = plane[0] + plane[1] * X + plane[2] * Y
            for j in range(hills.shape[0]):
                dx = X - hills[j, 1]
                dy = Y - hills[j, 2]
                z += hills[j, 0] * math.exp(-(dx * dx + dy * dy) / (2.0 * hills[j, 3] * hills[j, 3]))
            heights[r, c] = heights[r, c] + z


def _relief(
    p: SimParams, rng: np.random.Generator, inner: tuple[float, float, float, float],
    origin: tuple[float, float],
) -> tuple[tuple[float, float, float], np.ndarray]:
    """A regional slope (share ``relief_slope``) and broad hills and hollows, scaled to
    ``relief_m`` peak to peak and zero mean over the ``inner`` box (the flight area)."""
    x0, y0, x1, y1 = (inner[0] - origin[0], inner[1] - origin[1], inner[2] - origin[0],
                      inner[3] - origin[1])
    w, h = x1 - x0, y1 - y0
    diag = math.hypot(w, h)
    az = rng.uniform(0, 2 * math.pi)
    hills = np.array([
        (rng.uniform(0.5, 1.0) * (1.0 if k == 0 or rng.random() < 0.6 else -1.0),
         rng.uniform(x0 - 0.25 * w, x1 + 0.25 * w), rng.uniform(y0 - 0.25 * h, y1 + 0.25 * h),
         rng.uniform(0.2, 0.4) * diag)
        for k in range(HILLS)
    ])
    gx, gy = np.meshgrid(np.linspace(x0, x1, 65), np.linspace(y0, y1, 65))
    slope = math.cos(az) * gx + math.sin(az) * gy
    bumps = sum(a * np.exp(-((gx - cx) ** 2 + (gy - cy) ** 2) / (2 * s * s)) for a, cx, cy, s in hills)
    share = float(p.relief_slope)
    ks = share / max(float(np.ptp(slope)), 1e-9)
    kh = (1.0 - share) / max(float(np.ptp(bumps)), 1e-9)
    total = ks * slope + kh * bumps
    scale = p.relief_m / max(float(np.ptp(total)), 1e-9)
    hills[:, 0] *= kh * scale
    plane = (-scale * float(total.mean()), scale * ks * math.cos(az), scale * ks * math.sin(az))
    return plane, hills


# --------------------------------------------------------------------------
# The far ground (numba): the packed function beyond the scene's grid
# --------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def field_z(fp: np.ndarray, lx: float, ly: float) -> float:
    """Ground elevation (m) of the packed function at grid-local metres (lx east, ly north)."""
    X = lx + fp[6]
    Y = ly + fp[7]
    nw = int(fp[0])
    nh = int(fp[1])
    s = 0.0
    for k in range(nw):
        o = HEADER + 4 * k
        s += fp[o] * math.cos(fp[o + 1] * X + fp[o + 2] * Y + fp[o + 3])
    z = fp[2] + fp[3] * ((s - fp[4]) / fp[5] - 0.5)
    z += fp[8] + fp[9] * X + fp[10] * Y
    for j in range(nh):
        o = HEADER + 4 * nw + 4 * j
        dx = X - fp[o + 1]
        dy = Y - fp[o + 2]
        z += fp[o] * math.exp(-(dx * dx + dy * dy) * fp[o + 3])
    return z


@njit(cache=True, error_model="numpy")
def far_hit(fp, cell, W, H, ox, oy, oz, dx, dy, dz):
    """First hit (ray parameter t, NaN if none) of a ray with the far ground beyond the grid.

    The ray is in the ray caster's units (origin and direction in grid columns and
    rows, heights in metres). It is marched from where it leaves the grid's box,
    conservatively (steps of gap / closing-rate bound, never past the surface) to
    1 mm; rays that do not descend, or travel 50 km, miss.
    """
    if fp.shape[0] == 0 or dz >= 0.0:
        return np.nan
    inf = np.inf
    tx = inf
    ty = inf
    if dx > 0.0:
        tx = (W - ox) / dx
    elif dx < 0.0:
        tx = -ox / dx
    if dy > 0.0:
        ty = (H - oy) / dy
    elif dy < 0.0:
        ty = -oy / dy
    t = max(0.0, min(tx, ty))
    sxy = math.sqrt(dx * dx + dy * dy) * cell
    rate = -dz + fp[11] * sxy
    for _ in range(2000):
        gap = oz + t * dz - field_z(fp, (ox + t * dx) * cell, -(oy + t * dy) * cell)
        if gap < 1e-3:
            return t
        t += gap / rate
        if t * sxy > 50000.0:
            break
    return np.nan


@njit(cache=True, error_model="numpy")
def far_colour(fp, lx, ly, footprint, seed, palette, sun, lat, out):
    """Shaded colour of the far ground at grid-local metres: the open ground's cover
    (grass, meadow, soil, from the layout's noise) filtered to the pixel ``footprint`` (m)."""
    cover = fbm(fp[12] + lx, fp[13] + ly, COVER_NOISE[0], COVER_NOISE[1], COVER_NOISE[2],
                np.int64(fp[14]), lat)
    m = M.GRASS
    if cover > MEADOW_ABOVE:
        m = M.MEADOW
    elif cover < SOIL_BELOW:
        m = M.SOIL
    r, g, b = surface_colour(m, lx, ly, footprint, seed, lat, palette[m, 0], palette[m, 1],
                             palette[m, 2], 1.0, 1.0, 1.0, 0, 0.0, 0.0, 1.0, 0.0, 0.0)
    e = 0.5
    dzdx = (field_z(fp, lx + e, ly) - field_z(fp, lx - e, ly)) / (2.0 * e)
    dzdy = (field_z(fp, lx, ly + e) - field_z(fp, lx, ly - e)) / (2.0 * e)
    inv = 1.0 / math.sqrt(dzdx * dzdx + dzdy * dzdy + 1.0)
    shade = lambert(-dzdx * inv, -dzdy * inv, inv, sun)
    out[0] = min(255.0, r * shade)
    out[1] = min(255.0, g * shade)
    out[2] = min(255.0, b * shade)
