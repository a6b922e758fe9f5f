"""Procedural textures: hashed value noise and the albedo of every scene cell.

The texture is a function of grid-local metres (easting minus the grid's west
edge, northing minus its north edge), so every view of a point sees the same
colour. Noise octaves finer than three cells are left out and line patterns
(tile seams, joints, crop rows) are box-filtered over the cell, so that the
albedo raster holds no detail it cannot represent; the renderer filters it
further with a mip pyramid.

The albedo includes Lambertian shading of the top surface (sun from
``sun``), so that it is exactly what a true ortho shows.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from . import materials as M  # noqa: N812 - material constants read like enums

_GRASS = M.GRASS
_MEADOW = M.MEADOW
_SOIL = M.SOIL
_FIELD = M.FIELD
_GRAVEL = M.GRAVEL
_ASPHALT = M.ASPHALT
_PAINT = M.PAINT
_PAVING = M.PAVING
_ROOF_FLAT = M.ROOF_FLAT
_ROOF_TILE = M.ROOF_TILE
_ROOF_METAL = M.ROOF_METAL
_ROOF_UNIFORM = M.ROOF_UNIFORM
_ROOF_UNIT = M.ROOF_UNIT
_CHIMNEY = M.CHIMNEY
_WATER = M.WATER
_TREE = M.TREE
_KIND_BUILDING = M.KIND_BUILDING
_KIND_FIELD = M.KIND_FIELD
_AMBIENT = 0.35
# Rotation of each fBm octave (hides the lattice), precomputed.
_OCT_COS = tuple(math.cos(0.61 * k + 0.3) for k in range(16))
_OCT_SIN = tuple(math.sin(0.61 * k + 0.3) for k in range(16))
_OCT_COS_A = np.array(_OCT_COS)
_OCT_SIN_A = np.array(_OCT_SIN)


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def hash01(ix: int, iy: int, seed: int) -> float:
    """Uniform pseudo-random number in [0, 1) of an integer lattice point."""
    h = (ix * 0x27D4EB2D + iy * 0x165667B1 + seed * 0x9E3779B1 + 0x5BD1E995) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x85EBCA6B) & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & 0xFFFFFFFF
    h ^= h >> 16
    return h * (1.0 / 4294967296.0)


#: Random lattice of the value noise (fixed, independent of the simulation seed): each
#: octave and seed reads it at its own offset, so the texture is a pure function of position.
LATTICE_SIZE = 1024
LATTICE = np.random.default_rng(20240621).uniform(-1.0, 1.0, (LATTICE_SIZE, LATTICE_SIZE)).astype(
    np.float32
)
_LMASK = LATTICE_SIZE - 1


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def value_noise(x: float, y: float, seed: int, lat: np.ndarray) -> float:
    """Smooth value noise in [-1, 1] with unit lattice spacing (lattice table ``lat``)."""
    xf = math.floor(x)
    yf = math.floor(y)
    fx = x - xf
    fy = y - yf
    ix = np.int64(xf) + seed * 92821
    iy = np.int64(yf) + seed * 68917
    i0 = ix & _LMASK
    i1 = (ix + 1) & _LMASK
    j0 = iy & _LMASK
    j1 = (iy + 1) & _LMASK
    u = fx * fx * (3.0 - 2.0 * fx)
    v = fy * fy * (3.0 - 2.0 * fy)
    a = lat[j0, i0]
    b = lat[j0, i1]
    c = lat[j1, i0]
    d = lat[j1, i1]
    return a + (b - a) * u + (c - a) * v + (a - b - c + d) * u * v


@njit(cache=True, fastmath=True, error_model="numpy")
def fbm(
    x: float, y: float, wl_max: float, wl_min: float, gain: float, seed: int, lat: np.ndarray
) -> float:
    """Fractal sum of value-noise octaves from wavelength ``wl_max`` down to ``wl_min`` (m).

    Each octave is rotated to hide the lattice; the result is normalised to
    about [-1, 1]. Returns 0 when ``wl_min > wl_max``.
    """
    total = 0.0
    norm = 0.0
    amp = 1.0
    wl = wl_max
    k = 0
    while wl >= wl_min and k < 16:
        ca = _OCT_COS_A[k]
        sa = _OCT_SIN_A[k]
        xr = (ca * x - sa * y) / wl
        yr = (sa * x + ca * y) / wl
        total += amp * value_noise(xr + 17.3 * k, yr - 5.1 * k, seed + 1013 * k, lat)
        norm += amp
        amp *= gain
        wl *= 0.5
        k += 1
    if norm == 0.0:
        return 0.0
    return total / norm


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def line_coverage(d: float, half_width: float, cell: float) -> float:
    """Fraction of a cell (size ``cell``) covered by a line at distance ``d`` of half-width.

    Box-filtered so that thin periodic lines (seams, joints) do not alias.
    """
    lo = d - 0.5 * cell
    hi = d + 0.5 * cell
    a = max(lo, -half_width)
    b = min(hi, half_width)
    if b <= a:
        return 0.0
    return (b - a) / cell


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def periodic_line(s: float, period: float, half_width: float, cell: float) -> float:
    """Coverage of lines at every multiple of ``period`` along coordinate ``s`` (m)."""
    f = s / period
    d = (f - math.floor(f + 0.5)) * period
    return line_coverage(abs(d), half_width, cell)


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def _smooth01(x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


@njit(cache=True, fastmath=True, error_model="numpy")
def blobs(x: float, y: float, spacing: float, rmin: float, rmax: float, prob: float, cell: float,
          seed: int) -> float:
    """Soft round spots (tufts, stones, leaf clusters), at most one per ``spacing`` lattice cell.

    A cell holds a spot with probability ``prob``, of radius ``rmin..rmax``
    metres, bright or dark at random; returns its signed weight in [-1, 1]
    (0 outside spots). Edges soften over 60 % of the radius and at least a
    cell, so spots do not alias.
    """
    sx = x / spacing
    sy = y / spacing
    fx = math.floor(sx)
    fy = math.floor(sy)
    ix = np.int64(fx)
    iy = np.int64(fy)
    h = hash01(ix, iy, seed)
    if h >= prob:
        return 0.0
    rad = rmin + (rmax - rmin) * hash01(ix, iy, seed + 1)
    rl = min(rad / spacing * 1.4, 0.5)
    cx = rl + (1.0 - 2.0 * rl) * hash01(ix, iy, seed + 2)
    cy = rl + (1.0 - 2.0 * rl) * hash01(ix, iy, seed + 3)
    dx = (sx - fx - cx) * spacing
    dy = (sy - fy - cy) * spacing
    r2 = dx * dx + dy * dy
    if r2 >= 2.3 * rad * rad:  # beyond the largest extent of the spot
        return 0.0
    # elongated, randomly oriented, with a lobed outline (no trigonometry: cheap)
    ox = hash01(ix, iy, seed + 4) - 0.5
    oy = hash01(ix, iy, seed + 5) - 0.5
    on = math.sqrt(ox * ox + oy * oy) + 1e-9
    ca = ox / on
    sa = oy / on
    du = dx * ca + dy * sa
    dv = -dx * sa + dy * ca
    d = math.sqrt(du * du * 0.7 + dv * dv * 1.4)
    rr = math.sqrt(r2)
    if rr > 1e-9:
        c1 = du / rr
        c3 = c1 * (4.0 * c1 * c1 - 3.0)  # cos 3 theta
        c5 = c1 * (16.0 * c1**4 - 20.0 * c1 * c1 + 5.0)  # cos 5 theta
        d *= 1.0 + 0.12 * c3 + 0.06 * c5
    w = _smooth01((rad - d) / max(0.6 * rad, cell))
    amp = 0.5 + h / prob  # 0.5 .. 1.5
    return w * amp if h < 0.5 * prob else -w * (amp - 0.5)


@njit(cache=True, fastmath=True, error_model="numpy")
def surface_colour(
    m: int,
    x: float,
    y: float,
    cell: float,
    seed: int,
    lat: np.ndarray,
    r: float,
    g: float,
    b: float,
    tr: float,
    tg: float,
    tb: float,
    kind: int,
    ocx: float,
    ocy: float,
    oca: float,
    osa: float,
    param: float,
) -> tuple[float, float, float]:
    """Unshaded colour (8-bit RGB floats) of material ``m`` at local (x, y) metres.

    ``(r, g, b)`` is the material's base colour; the object's kind, tint
    ``(tr, tg, tb)``, centre ``(ocx, ocy)`` (local m), axis ``(oca, osa)``
    and parameter come from the object table (scalars, for a cheap call).
    """
    wl_min = 3.0 * cell
    f = 1.0
    if m == _GRASS or m == _MEADOW:  # noqa: SIM109 - plain comparisons for numba
        large = fbm(x, y, 24.0, 3.0, 0.5, seed + 11, lat)
        fine = fbm(x, y, 2.0, wl_min, 0.72, seed + 12, lat)
        dry = _smooth01(0.5 + 0.9 * large) * 0.45
        r = r + (150.0 - r) * dry
        g = g + (146.0 - g) * dry
        b = b + (76.0 - b) * dry
        f = 1.0 + 0.16 * large + 0.42 * fine
        f *= 1.0 + 0.24 * blobs(x, y, 0.8, 0.12, 0.35, 0.55, cell, seed + 14) + 0.26 * blobs(
            x, y, 2.6, 0.3, 1.1, 0.45, cell, seed + 15
        )
        if m == _MEADOW:
            # flowers and seed heads: bright dots on a 0.18 m lattice
            sx = x / 0.18
            sy = y / 0.18
            hx = math.floor(sx)
            hy = math.floor(sy)
            hv = hash01(np.int64(hx), np.int64(hy), seed + 13)
            if hv > 0.93:
                dx = sx - hx - 0.5
                dy = sy - hy - 0.5
                w = _smooth01(1.0 - math.sqrt(dx * dx + dy * dy) * 2.2)
                if hv > 0.965:
                    r = r + (235.0 - r) * w
                    g = g + (228.0 - g) * w
                    b = b + (205.0 - b) * w
                else:
                    r = r + (225.0 - r) * w
                    g = g + (200.0 - g) * w
                    b = b + (60.0 - b) * w
    elif m == _SOIL:
        f = 1.0 + 0.18 * fbm(x, y, 12.0, 1.5, 0.5, seed + 21, lat) + 0.30 * fbm(
            x, y, 1.0, wl_min, 0.7, seed + 22, lat
        )
        f *= 1.0 + 0.35 * blobs(x, y, 0.6, 0.06, 0.22, 0.5, cell, seed + 23)
    elif m == _FIELD:
        ca = 1.0
        sa = 0.0
        period = 0.75
        cx = 0.0
        cy = 0.0
        if kind == _KIND_FIELD:
            ca = oca
            sa = osa
            period = param
            cx = ocx
            cy = ocy
        v = -(x - cx) * sa + (y - cy) * ca
        u = (x - cx) * ca + (y - cy) * sa
        # crop rows, box-filtered: coverage of a row of half-width period/4
        row = periodic_line(v, period, 0.22 * period, cell)
        crop_r = 70.0 * tr
        crop_g = 112.0 * tg
        crop_b = 48.0 * tb
        cv = 1.0 + 0.25 * fbm(u, v, 1.5, wl_min, 0.65, seed + 31, lat)
        r = r + (crop_r * cv - r) * row
        g = g + (crop_g * cv - g) * row
        b = b + (crop_b * cv - b) * row
        f = 1.0 + 0.12 * fbm(x, y, 20.0, 2.0, 0.5, seed + 32, lat) + 0.12 * fbm(
            x, y, 1.0, wl_min, 0.6, seed + 33, lat
        )
    elif m == _GRAVEL:
        f = 1.0 + 0.36 * fbm(x, y, 0.6, wl_min, 0.8, seed + 41, lat) + 0.08 * fbm(
            x, y, 8.0, 1.0, 0.5, seed + 42, lat
        )
    elif m == _ASPHALT:
        large = fbm(x, y, 16.0, 2.0, 0.5, seed + 51, lat)
        f = 1.0 + 0.10 * large + 0.24 * fbm(x, y, 0.8, wl_min, 0.75, seed + 52, lat)
        patch = fbm(x, y, 6.0, 1.5, 0.5, seed + 53, lat)
        if patch > 0.35:
            f *= 0.78
        crack = abs(fbm(x, y, 3.0, 0.4, 0.5, seed + 54, lat))
        f *= 1.0 - 0.35 * line_coverage(crack * 3.0, 0.02, cell)
    elif m == _PAINT:
        f = 1.0 + 0.06 * fbm(x, y, 1.0, wl_min, 0.6, seed + 61, lat)
    elif m == _PAVING:
        ca = 1.0
        sa = 0.0
        if kind == _KIND_BUILDING:
            ca = oca
            sa = osa
        u = x * ca + y * sa
        v = -x * sa + y * ca
        su = 0.6
        sv = 0.4
        rowi = math.floor(v / sv)
        uo = u + 0.5 * su * (rowi % 2)
        coli = math.floor(uo / su)
        joint = max(periodic_line(uo, su, 0.012, cell), periodic_line(v, sv, 0.012, cell))
        slab = hash01(np.int64(coli), np.int64(rowi), seed + 71)
        f = (1.0 + 0.16 * (slab - 0.5) + 0.12 * fbm(x, y, 0.5, wl_min, 0.7, seed + 72, lat)) * (
            1.0 - 0.45 * joint
        )
    elif m == _ROOF_FLAT:
        r *= tr
        g *= tg
        b *= tb
        f = (
            1.0
            + 0.12 * fbm(x, y, 8.0, 1.0, 0.5, seed + 81, lat)
            + 0.26 * fbm(x, y, 0.8, wl_min, 0.75, seed + 82, lat)
        )
        stain = fbm(x, y, 3.0, 0.5, 0.5, seed + 83, lat)
        if stain > 0.4:
            f *= 0.85
        f *= 1.0 + 0.25 * blobs(x, y, 1.6, 0.15, 0.55, 0.4, cell, seed + 84)
    elif m == _ROOF_TILE or m == _ROOF_METAL:  # noqa: SIM109
        r *= tr
        g *= tg
        b *= tb
        ca = oca
        sa = osa
        cx = ocx
        cy = ocy
        u = (x - cx) * ca + (y - cy) * sa  # along the ridge
        v = abs(-(x - cx) * sa + (y - cy) * ca)  # distance from the ridge
        if m == _ROOF_TILE:
            tv = 0.34
            tu = 0.25
            rowi = math.floor(v / tv)
            fr = v / tv - rowi
            uo = u + 0.5 * tu * (rowi % 2)
            coli = math.floor(uo / tu)
            tile = hash01(np.int64(coli), np.int64(rowi), seed + 91)
            seam = periodic_line(uo, tu, 0.012, cell)
            edge = periodic_line(v, tv, 0.02, cell)
            f = (0.82 + 0.3 * fr) * (1.0 + 0.22 * (tile - 0.5))
            f *= (1.0 - 0.4 * seam) * (1.0 - 0.5 * edge)
            f *= 1.0 + 0.12 * fbm(x, y, 4.0, wl_min, 0.6, seed + 92, lat)
            moss = fbm(x, y, 2.5, 0.4, 0.5, seed + 93, lat)
            if moss > 0.45:
                w = min(1.0, (moss - 0.45) * 4.0)
                r = r + (88.0 - r) * w * 0.6
                g = g + (94.0 - g) * w * 0.6
                b = b + (60.0 - b) * w * 0.6
        else:
            seam = periodic_line(u, 0.55, 0.025, cell)
            f = (1.0 + 0.3 * seam) * (1.0 + 0.06 * fbm(x, y, 3.0, wl_min, 0.6, seed + 95, lat))
            streak = fbm(u * 0.3, v * 3.0, 1.0, 0.05, 0.5, seed + 96, lat)
            f *= 1.0 + 0.08 * streak
    elif m == _ROOF_UNIFORM:
        f = 1.0 + 0.006 * fbm(x, y, 12.0, 3.0, 0.5, seed + 101, lat)
    elif m == _ROOF_UNIT:
        f = (1.0 + 0.05 * fbm(x, y, 0.5, wl_min, 0.6, seed + 111, lat)) * (
            1.0 - 0.25 * periodic_line(x + y, 0.15, 0.02, cell)
        )
    elif m == _CHIMNEY:
        f = 1.0 + 0.15 * fbm(x, y, 0.5, wl_min, 0.6, seed + 121, lat)
    elif m == _WATER:
        f = 1.0 + 0.03 * fbm(x, y, 10.0, 2.0, 0.5, seed + 131, lat)
    elif m == _TREE:
        r *= tr
        g *= tg
        b *= tb
        leaves = fbm(x, y, 1.2, wl_min, 0.78, seed + 141, lat)
        clumps = fbm(x, y, 2.5, 0.6, 0.5, seed + 142, lat)
        f = 1.0 + 0.38 * leaves + 0.18 * clumps
        f *= 1.0 + 0.3 * blobs(x, y, 0.7, 0.12, 0.32, 0.7, cell, seed + 143)
    return r * f, g * f, b * f


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def lambert(nx: float, ny: float, nz: float, sun: np.ndarray) -> float:
    """Shading factor of a unit normal, 1 for a horizontal surface."""
    d = nx * sun[0] + ny * sun[1] + nz * sun[2]
    if d < 0.0:
        d = 0.0
    return (_AMBIENT + (1.0 - _AMBIENT) * d) / (_AMBIENT + (1.0 - _AMBIENT) * sun[2])


@njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def compose_albedo(
    heights: np.ndarray,
    mat: np.ndarray,
    obj: np.ndarray,
    objtab: np.ndarray,
    palette: np.ndarray,
    cell: float,
    seed: int,
    sun: np.ndarray,
    lat: np.ndarray,
    out: np.ndarray,
) -> None:
    """Fill ``out`` (rows, cols, 3) uint8 with the shaded albedo of every cell.

    ``heights`` (rows, cols) metres; ``mat``/``obj`` material and object id per
    cell; ``sun`` unit vector towards the sun (east, north, up). Cell (r, c)
    has its centre at local ((c + 0.5) cell, -(r + 0.5) cell).
    """
    rows, cols = heights.shape
    thr = 4.0 * cell
    for r in prange(rows):
        rgb = np.empty(3)
        for c in range(cols):
            h0 = heights[r, c]
            # Normal from neighbouring heights, one-sided across steps (walls, crowns).
            hl = heights[r, c - 1] if c > 0 else h0
            hr = heights[r, c + 1] if c < cols - 1 else h0
            hn = heights[r - 1, c] if r > 0 else h0
            hs = heights[r + 1, c] if r < rows - 1 else h0
            if abs(hl - h0) > thr:
                hl = h0
            if abs(hr - h0) > thr:
                hr = h0
            if abs(hn - h0) > thr:
                hn = h0
            if abs(hs - h0) > thr:
                hs = h0
            dzdx = (hr - hl) / (2.0 * cell)
            dzdy = (hn - hs) / (2.0 * cell)
            inv = 1.0 / math.sqrt(dzdx * dzdx + dzdy * dzdy + 1.0)
            shade = lambert(-dzdx * inv, -dzdy * inv, inv, sun)
            x = (c + 0.5) * cell
            y = -(r + 0.5) * cell
            m = np.int64(mat[r, c])
            o = np.int64(obj[r, c])
            rgb[0], rgb[1], rgb[2] = surface_colour(
                m, x, y, cell, seed, lat, palette[m, 0], palette[m, 1], palette[m, 2],
                objtab[o, 10], objtab[o, 11], objtab[o, 12], np.int64(objtab[o, 0]),
                objtab[o, 1], objtab[o, 2], objtab[o, 3], objtab[o, 4], objtab[o, 16],
            )
            for k in range(3):
                v = rgb[k] * shade
                if v < 0.0:
                    v = 0.0
                elif v > 255.0:
                    v = 255.0
                out[r, c, k] = np.uint8(v + 0.5)


@njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def _fbm_patch(x0, y1, cell, rows, cols, wl_max, wl_min, gain, seed, lat):
    out = np.empty((rows, cols), dtype=np.float32)
    for r in prange(rows):
        y = y1 - (r + 0.5) * cell
        for c in range(cols):
            out[r, c] = fbm(x0 + (c + 0.5) * cell, y, wl_max, wl_min, gain, seed, lat)
    return out


def fbm_patch(
    x0: float, y1: float, cell: float, rows: int, cols: int, wl_max: float, wl_min: float,
    gain: float, seed: int,
) -> np.ndarray:
    """(rows, cols) float32 of :func:`fbm` at cell centres ``(x0 + (c+.5) cell, y1 - (r+.5) cell)``
    (``x0`` west, ``y1`` north edge of the patch; any consistent metric frame)."""
    return _fbm_patch(float(x0), float(y1), float(cell), int(rows), int(cols), float(wl_max),
                      float(wl_min), float(gain), int(seed), LATTICE)
