"""Ray casting of the column height field: frames, depth maps and single rays.

Every pixel's ray (from the camera's distorted pixel grid, undistorted with
:meth:`CameraModel.pixel_rays`, rotated by ``R^T``) is marched through the
scene's columns with a two-level DDA: blocks of ``BLOCK`` x ``BLOCK`` cells
whose maximum height is above the ray are searched cell by cell. A ray
hits either the flat top of a column (texture from the albedo mip pyramid,
level chosen from the pixel footprint) or its vertical side (a building wall
with windows when the column is a building and the step is high, else the
texture at that point). ``t`` along ``d = R^T (x, y, 1)`` is the z-depth.
A scene with a far ground (``Scene.far``) continues the bare ground beyond
the grid: a ray that leaves the grid descending hits it (kind ``FAR``).

Grid units inside the kernels: ``gx = (x - x0) / cell`` (columns) and
``gy = (y1 - y) / cell`` (rows; ``x0`` the grid's west, ``y1`` its north
edge); heights stay in metres.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit, prange

from ..model import CameraModel, Pose
from . import materials as M  # noqa: N812 - material constants read like enums
from .scene import Scene
from .terrain import far_colour, far_hit
from .texture import LATTICE, fbm, hash01, lambert

BLOCK = 16
MISS = 0
TOP = 1
SIDE = 2
FAR = 3
SKY = (206.0, 214.0, 224.0)

_ROOF_FLAT = M.ROOF_FLAT
_CHIMNEY = M.CHIMNEY
_KIND_BUILDING = M.KIND_BUILDING
_TREE = M.TREE


@njit(cache=True, error_model="numpy")
def _cast(hgt, bmax, B, ox, oy, oz, dx, dy, dz, zmax, zmin):
    """March one ray; returns (t, kind, row, col, axis, prev_row, prev_col).

    ``axis`` is the face a side hit went through (0: a column edge, x face;
    1: a row edge, y face); ``prev_*`` the cell the ray came from (-1 outside).
    """
    H, W = hgt.shape
    Hb, Wb = bmax.shape
    inf = np.inf
    t0 = 0.0
    t1 = inf
    if dz < 0.0:
        if oz > zmax:
            t0 = (zmax - oz) / dz
        t1 = (zmin - 1.0 - oz) / dz
    elif oz > zmax:
        return np.nan, MISS, -1, -1, -1, -1, -1
    elif dz > 0.0:
        t1 = (zmax - oz) / dz
    # x and y slabs of the grid
    if dx > 0.0:
        t0 = max(t0, (0.0 - ox) / dx)
        t1 = min(t1, (W - ox) / dx)
    elif dx < 0.0:
        t0 = max(t0, (W - ox) / dx)
        t1 = min(t1, (0.0 - ox) / dx)
    elif ox < 0.0 or ox > W:
        return np.nan, MISS, -1, -1, -1, -1, -1
    if dy > 0.0:
        t0 = max(t0, (0.0 - oy) / dy)
        t1 = min(t1, (H - oy) / dy)
    elif dy < 0.0:
        t0 = max(t0, (H - oy) / dy)
        t1 = min(t1, (0.0 - oy) / dy)
    elif oy < 0.0 or oy > H:
        return np.nan, MISS, -1, -1, -1, -1, -1
    if not t0 < t1:
        return np.nan, MISS, -1, -1, -1, -1, -1

    px = ox + t0 * dx
    py = oy + t0 * dy
    bc = min(max(int(math.floor(px / B)), 0), Wb - 1)
    br = min(max(int(math.floor(py / B)), 0), Hb - 1)
    if dx > 0.0:
        sbx = 1
        tmx = ((bc + 1) * B - ox) / dx
        tdx = B / dx
    elif dx < 0.0:
        sbx = -1
        tmx = (bc * B - ox) / dx
        tdx = -B / dx
    else:
        sbx = 0
        tmx = inf
        tdx = inf
    if dy > 0.0:
        sby = 1
        tmy = ((br + 1) * B - oy) / dy
        tdy = B / dy
    elif dy < 0.0:
        sby = -1
        tmy = (br * B - oy) / dy
        tdy = -B / dy
    else:
        sby = 0
        tmy = inf
        tdy = inf
    sx = sbx
    sy = sby
    t = t0
    axis = -1
    while True:
        texit = min(tmx, tmy, t1)
        zlow = oz + texit * dz if dz < 0.0 else oz + t * dz
        if zlow <= bmax[br, bc]:
            cmin = bc * B
            cmax = min(cmin + B, W) - 1
            rmin = br * B
            rmax = min(rmin + B, H) - 1
            px = ox + t * dx
            py = oy + t * dy
            c = min(max(int(math.floor(px)), cmin), cmax)
            r = min(max(int(math.floor(py)), rmin), rmax)
            if dx > 0.0:
                tfx = (c + 1 - ox) / dx
                tfdx = 1.0 / dx
            elif dx < 0.0:
                tfx = (c - ox) / dx
                tfdx = -1.0 / dx
            else:
                tfx = inf
                tfdx = inf
            if dy > 0.0:
                tfy = (r + 1 - oy) / dy
                tfdy = 1.0 / dy
            elif dy < 0.0:
                tfy = (r - oy) / dy
                tfdy = -1.0 / dy
            else:
                tfy = inf
                tfdy = inf
            tc = t
            fax = axis
            if fax == 0:
                pr = r
                pc = c - sx
            elif fax == 1:
                pr = r - sy
                pc = c
            else:
                pr = -1
                pc = -1
            while True:
                h = hgt[r, c]
                zin = oz + tc * dz
                if zin <= h:
                    if fax < 0:
                        return tc, TOP, r, c, -1, -1, -1
                    if pr < 0 or pr >= H or pc < 0 or pc >= W:
                        pr = -1
                        pc = -1
                    return tc, SIDE, r, c, fax, pr, pc
                tn = min(tfx, tfy)
                if tn > texit:
                    tn = texit
                if oz + tn * dz <= h:
                    return (h - oz) / dz, TOP, r, c, -1, -1, -1
                if tn >= texit:
                    break
                pr = r
                pc = c
                if tfx < tfy:
                    c += sx
                    tc = tfx
                    tfx += tfdx
                    fax = 0
                else:
                    r += sy
                    tc = tfy
                    tfy += tfdy
                    fax = 1
                if c < cmin or c > cmax or r < rmin or r > rmax:
                    break
        if texit >= t1:
            return np.nan, MISS, -1, -1, -1, -1, -1
        if tmx < tmy:
            bc += sbx
            t = tmx
            tmx += tdx
            axis = 0
        else:
            br += sby
            t = tmy
            tmy += tdy
            axis = 1
        if bc < 0 or bc >= Wb or br < 0 or br >= Hb:
            return np.nan, MISS, -1, -1, -1, -1, -1


@njit(cache=True, inline="always", error_model="numpy")
def _bilinear(texels, meta, L, gx, gy, w, out):
    off = meta[L, 0]
    h = meta[L, 1]
    wd = meta[L, 2]
    scale = 1.0 / (1 << L)
    u = gx * scale - 0.5
    v = gy * scale - 0.5
    fu0 = math.floor(u)
    fv0 = math.floor(v)
    fu = u - fu0
    fv = v - fv0
    i0 = min(max(int(fu0), 0), wd - 1)
    i1 = min(max(int(fu0) + 1, 0), wd - 1)
    j0 = min(max(int(fv0), 0), h - 1)
    j1 = min(max(int(fv0) + 1, 0), h - 1)
    w00 = (1.0 - fu) * (1.0 - fv) * w
    w10 = fu * (1.0 - fv) * w
    w01 = (1.0 - fu) * fv * w
    w11 = fu * fv * w
    a00 = off + (j0 * wd + i0) * 3
    a10 = off + (j0 * wd + i1) * 3
    a01 = off + (j1 * wd + i0) * 3
    a11 = off + (j1 * wd + i1) * 3
    for k in range(3):
        out[k] += (
            w00 * texels[a00 + k] + w10 * texels[a10 + k] + w01 * texels[a01 + k]
            + w11 * texels[a11 + k]
        )


@njit(cache=True, inline="always", error_model="numpy")
def _sample(texels, meta, gx, gy, level, out):
    """Trilinear sample of the mip pyramid at grid point (gx, gy), fractional ``level``."""
    out[0] = 0.0
    out[1] = 0.0
    out[2] = 0.0
    nl = meta.shape[0]
    if level <= 0.0:
        _bilinear(texels, meta, 0, gx, gy, 1.0, out)
        return
    if level >= nl - 1:
        _bilinear(texels, meta, nl - 1, gx, gy, 1.0, out)
        return
    L = int(math.floor(level))
    f = level - L
    _bilinear(texels, meta, L, gx, gy, 1.0 - f, out)
    _bilinear(texels, meta, L + 1, gx, gy, f, out)


@njit(cache=True, error_model="numpy")
def _wall(o, hx, hy, hz, objtab, cell, seed, sun, lat, out):
    """Colour of a building wall at local metres (hx, hy, hz) of object ``o``."""
    cx = objtab[o, 1]
    cy = objtab[o, 2]
    ca = objtab[o, 3]
    sa = objtab[o, 4]
    hu = objtab[o, 5]
    hv = objtab[o, 6]
    u = (hx - cx) * ca + (hy - cy) * sa
    v = -(hx - cx) * sa + (hy - cy) * ca
    if hu - abs(u) < hv - abs(v):
        sgn = 1.0 if u >= 0.0 else -1.0
        nx = sgn * ca
        ny = sgn * sa
        s = v
    else:
        sgn = 1.0 if v >= 0.0 else -1.0
        nx = -sgn * sa
        ny = sgn * ca
        s = u
    zz = hz - objtab[o, 7]
    r = objtab[o, 13]
    g = objtab[o, 14]
    b = objtab[o, 15]
    f = 1.0 + 0.07 * fbm(s, zz, 2.0, 0.06, 0.6, seed + 151, lat)
    if zz < 0.35:  # plinth
        f *= 0.7
    if objtab[o, 0] == _KIND_BUILDING and zz < objtab[o, 8] - 0.4:
        fz = zz - 3.0 * math.floor(zz / 3.0)
        ps = s + 0.35 * hu
        fs = ps - 2.6 * math.floor(ps / 2.6)
        if 0.9 < fz < 2.3 and 0.7 < fs < 1.9:
            if 0.96 < fz < 2.24 and 0.76 < fs < 1.84:  # glass with a frame
                k = hash01(np.int64(math.floor(ps / 2.6)), np.int64(math.floor(zz / 3.0)), seed)
                r = 38.0 + 40.0 * k
                g = 48.0 + 42.0 * k
                b = 60.0 + 45.0 * k
                f = 1.0 + 0.15 * (fz - 1.6)
            else:
                r = 235.0
                g = 235.0
                b = 230.0
                f = 1.0
    shade = lambert(nx, ny, 0.0, sun)
    out[0] = r * f * shade
    out[1] = g * f * shade
    out[2] = b * f * shade


@njit(cache=True, inline="always", error_model="numpy")
def _shade(t, kind, r, c, pr, pc, ox, oy, oz, dx, dy, dz, hgt, mat, obj, objtab, texels, meta,
           palette, cell, seed, sun, lod, lat, far, out):
    if kind == MISS:
        out[0] = SKY[0]
        out[1] = SKY[1]
        out[2] = SKY[2]
        return
    gx = ox + t * dx
    gy = oy + t * dy
    hz = oz + t * dz
    if kind == FAR:  # pixel footprint stretched by the incidence (at most 8 x)
        hx = dx * cell
        hy = dy * cell
        stretch = min(8.0, math.sqrt(hx * hx + hy * hy + dz * dz) / max(abs(dz), 1e-9))
        far_colour(far, gx * cell, -gy * cell, max(cell, t * lod * stretch), seed, palette, sun,
                   lat, out)
        return
    dim = 1.0
    if kind == SIDE:
        m = mat[r, c]
        hprev = -1e30 if pr < 0 else hgt[pr, pc]
        step = hgt[r, c] - hprev
        if m >= _ROOF_FLAT and m <= _CHIMNEY and step > 0.25:
            _wall(np.int64(obj[r, c]), gx * cell, -gy * cell, hz, objtab, cell, seed, sun, lat,
                  out)
            return
        if m == _TREE and step > 0.25:
            # the side of a crown: its foliage, shadowed and darker towards the ground; the
            # texture is read inwards from the crown edge by the depth below the top, so
            # that it does not streak vertically
            below = hgt[r, c] - hz
            dim = 0.3 + 0.35 * min(1.0, max(0.0, 1.0 - below / 4.0))
            o = np.int64(obj[r, c])
            ex = gx * cell - objtab[o, 1]
            ey = -gy * cell - objtab[o, 2]
            n = math.sqrt(ex * ex + ey * ey)
            if n > 1e-6:
                k = min(0.6 * below, 0.8 * objtab[o, 5]) / n
                gx -= k * ex / cell
                gy += k * ey / cell
    fp = t * lod
    level = math.log2(max(fp / cell, 1e-6))
    _sample(texels, meta, gx, gy, level, out)
    if dim != 1.0:
        out[0] *= dim
        out[1] *= dim
        out[2] *= dim


@njit(parallel=True, cache=True, error_model="numpy")
def render_kernel(hgt, bmax, B, mat, obj, objtab, texels, meta, palette, cell, seed, sun,
                  rays, ss, centre_rays, Rt, ox, oy, oz, zmax, zmin, lod, lat, far, out_rgb,
                  out_depth):
    """Render ``out_rgb`` (H, W, 3) float32 and ``out_depth`` (H, W) float32 (NaN = miss).

    ``rays`` (H*ss, W*ss, 3) camera-frame rays (z = 1) of the sub-samples,
    ``centre_rays`` (H, W, 3) those of the pixel centres (depth), ``Rt`` the
    camera-to-world rotation, (ox, oy) the camera centre in grid units and
    ``oz`` in metres, ``lod`` the pixel footprint per metre of depth, ``far``
    the packed far ground (empty: none).
    """
    H, W = out_depth.shape
    GH, GW = hgt.shape
    nsub = ss * ss
    inv = 1.0 / nsub
    nray = nsub if ss == 1 else nsub + 1  # with supersampling, one more ray: the depth's
    for v in prange(H):
        col = np.empty(3)
        for u in range(W):
            ar = 0.0
            ag = 0.0
            ab = 0.0
            tdep = np.nan
            for k in range(nray):
                if k < nsub:
                    a = k // ss
                    b = k - a * ss
                    rx = rays[v * ss + a, u * ss + b, 0]
                    ry = rays[v * ss + a, u * ss + b, 1]
                    rz = rays[v * ss + a, u * ss + b, 2]
                else:
                    rx = centre_rays[v, u, 0]
                    ry = centre_rays[v, u, 1]
                    rz = centre_rays[v, u, 2]
                wx = Rt[0, 0] * rx + Rt[0, 1] * ry + Rt[0, 2] * rz
                wy = Rt[1, 0] * rx + Rt[1, 1] * ry + Rt[1, 2] * rz
                wz = Rt[2, 0] * rx + Rt[2, 1] * ry + Rt[2, 2] * rz
                dx = wx / cell
                dy = -wy / cell
                t, kind, r, c, _axis, pr, pc = _cast(hgt, bmax, B, ox, oy, oz, dx, dy, wz, zmax,
                                                     zmin)
                if kind == MISS and far.shape[0] > 0:
                    tf = far_hit(far, cell, GW, GH, ox, oy, oz, dx, dy, wz)
                    if tf == tf:
                        t = tf
                        kind = FAR
                if k < nsub:
                    _shade(t, kind, r, c, pr, pc, ox, oy, oz, dx, dy, wz, hgt, mat, obj, objtab,
                           texels, meta, palette, cell, seed, sun, lod, lat, far, col)
                    ar += col[0]
                    ag += col[1]
                    ab += col[2]
                if k == nray - 1:
                    tdep = t
            out_rgb[v, u, 0] = ar * inv
            out_rgb[v, u, 1] = ag * inv
            out_rgb[v, u, 2] = ab * inv
            out_depth[v, u] = tdep


@njit(parallel=True, cache=True, error_model="numpy")
def cast_kernel(hgt, bmax, B, origins, dirs, zmax, zmin, far, cell, out_t, out_kind, out_cell):
    """Cast N rays given in grid units (origins (N, 3), dirs (N, 3)); fill t, kind, (row, col)
    ((-1, -1) off the grid); ``far`` the packed far ground (empty: none), ``cell`` metres."""
    n = origins.shape[0]
    GH, GW = hgt.shape
    for i in prange(n):
        t, kind, r, c, _axis, _pr, _pc = _cast(hgt, bmax, B, origins[i, 0], origins[i, 1],
                                            origins[i, 2], dirs[i, 0], dirs[i, 1], dirs[i, 2],
                                            zmax, zmin)
        if kind == MISS and far.shape[0] > 0:
            tf = far_hit(far, cell, GW, GH, origins[i, 0], origins[i, 1], origins[i, 2],
                         dirs[i, 0], dirs[i, 1], dirs[i, 2])
            if tf == tf:
                t = tf
                kind = FAR
        out_t[i] = t
        out_kind[i] = kind
        out_cell[i, 0] = r
        out_cell[i, 1] = c


# --------------------------------------------------------------------------
# Python API
# --------------------------------------------------------------------------
def block_max(heights: np.ndarray, block: int = BLOCK) -> np.ndarray:
    """Maximum height of every ``block`` x ``block`` tile (float32, edges padded)."""
    rows, cols = heights.shape
    rb, cb = -(-rows // block), -(-cols // block)
    pad = np.full((rb * block, cb * block), -np.inf, dtype=np.float32)
    pad[:rows, :cols] = heights
    return pad.reshape(rb, block, cb, block).max(axis=(1, 3))


class Renderer:
    """Renders frames of one scene with one camera (rays and pyramids computed once)."""

    def __init__(self, scene: Scene, camera: CameraModel, supersample: int = 1) -> None:
        self.scene = scene
        self.camera = camera
        self.ss = int(supersample)
        self.bmax = scene.block_max()
        self.texels, self.meta = scene.mips()
        zmin, zmax = scene.z_range
        self.zmin, self.zmax = zmin, zmax
        self.centre_rays = camera_rays(camera, 1)
        self.rays = self.centre_rays if self.ss == 1 else camera_rays(camera, self.ss)
        self.far = _far(scene)

    def render(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame: (rgb (H, W, 3) float32 0..255, depth (H, W) float32 m, NaN = sky)."""
        g = self.scene.grid
        C = np.asarray(pose.C, dtype=np.float64)
        Rt = np.ascontiguousarray(np.asarray(pose.R, dtype=np.float64).T)
        rgb = np.empty((self.camera.height, self.camera.width, 3), dtype=np.float32)
        depth = np.empty((self.camera.height, self.camera.width), dtype=np.float32)
        lod = 1.0 / (self.camera.fx * self.ss)
        render_kernel(
            self.scene.heights, self.bmax, BLOCK, self.scene.material, self.scene.obj,
            self.scene.objtab, self.texels, self.meta, M.PALETTE, float(g.cell),
            int(self.scene.seed % 1000003), np.asarray(self.scene.sun, dtype=np.float64),
            self.rays, self.ss, self.centre_rays, Rt, (C[0] - g.x0) / g.cell,
            (g.y1 - C[1]) / g.cell, float(C[2]), self.zmax, self.zmin, lod, LATTICE, self.far, rgb,
            depth,
        )
        return rgb, depth


def camera_rays(camera: CameraModel, supersample: int = 1) -> np.ndarray:
    """Camera-frame rays (z = 1) of every (sub-)pixel: (H*s, W*s, 3) float32.

    Sub-pixel ``(a, b)`` of pixel ``(u, v)`` sits at ``u + (b + 0.5)/s - 0.5``,
    ``v + (a + 0.5)/s - 0.5`` in the distorted image. The undistortion is
    OpenCV's iterative one (the model of :meth:`CameraModel.pixel_rays`,
    iterated to 1e-14), which is the same to double precision and faster.
    """
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(camera.width)[:, None] + offs[None, :]).reshape(-1)
    vs = (np.arange(camera.height)[:, None] + offs[None, :]).reshape(-1)
    out = np.empty((len(vs), len(us), 3), dtype=np.float32)
    out[..., 2] = 1.0
    if not camera.has_distortion:
        out[..., 0] = ((us - camera.cx) / camera.fx)[None, :]
        out[..., 1] = ((vs - camera.cy) / camera.fy)[:, None]
        return out
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    chunk = max(1, 1_000_000 // max(1, len(us)))
    for r0 in range(0, len(vs), chunk):
        r1 = min(len(vs), r0 + chunk)
        uv = np.empty((r1 - r0, len(us), 2), dtype=np.float64)
        uv[..., 0] = us[None, :]
        uv[..., 1] = vs[r0:r1, None]
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.dist, criteria=criteria)
        out[r0:r1, :, :2] = xy.reshape(r1 - r0, len(us), 2)
    return out


def cast_rays(
    scene: Scene, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast rays given in CRS metres: origins (N, 3), directions (N, 3) (any length).

    Returns ``(t, kind, points)``: the ray parameter of the first hit (NaN for a
    miss; the hit is ``origin + t * direction``), the hit kind (0 miss, 1 top
    of a column, 2 side of a column, e.g. a wall, 3 the far ground beyond the
    grid) and the hit points (N, 3).
    """
    g = scene.grid
    o = np.atleast_2d(np.asarray(origins, dtype=np.float64))
    d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    og = np.column_stack([(o[:, 0] - g.x0) / g.cell, (g.y1 - o[:, 1]) / g.cell, o[:, 2]])
    dg = np.column_stack([d[:, 0] / g.cell, -d[:, 1] / g.cell, d[:, 2]])
    n = len(og)
    t = np.empty(n)
    kind = np.empty(n, dtype=np.int64)
    cells = np.empty((n, 2), dtype=np.int64)
    zmin, zmax = scene.z_range
    cast_kernel(scene.heights, scene.block_max(), BLOCK, og, dg, zmax, zmin, _far(scene),
                float(g.cell), t, kind, cells)
    return t, kind, o + t[:, None] * d


def _far(scene: Scene) -> np.ndarray:
    """The scene's packed far ground, or an empty array (none)."""
    return np.zeros(0) if scene.far is None else np.ascontiguousarray(scene.far, dtype=np.float64)


def warmup() -> float:
    """Compile (or load from numba's cache) every simulator kernel on a tiny scene.

    Returns the seconds it took: the first call in a fresh environment pays
    the numba compilation, later ones only load the cached machine code.
    """
    import time

    from ..geometry import rotation_from_ypr
    from ..products.grid import Grid
    from .texture import fbm_patch

    t = time.perf_counter()
    n = 64
    heights = np.zeros((n, n), dtype=np.float32)
    heights[20:40, 20:40] = 5.0
    material = np.zeros((n, n), dtype=np.uint8)
    material[20:40, 20:40] = M.ROOF_FLAT
    obj = np.zeros((n, n), dtype=np.uint16)
    obj[20:40, 20:40] = 1
    objtab = np.zeros((2, M.OBJ_COLUMNS))
    objtab[1, M.OBJ_KIND] = M.KIND_BUILDING
    objtab[1, M.OBJ_CX : M.OBJ_CX + 2] = (3.0, -3.0)
    objtab[1, M.OBJ_COS] = 1.0
    objtab[1, M.OBJ_HU : M.OBJ_HU + 2] = 1.0
    objtab[:, M.OBJ_TINT : M.OBJ_TINT + 3] = 1.0
    scene = Scene(Grid(0.0, 6.4, 0.1, n, n), "EPSG:32633", heights, material, obj, objtab)
    fbm_patch(0.0, 0.0, 1.0, 4, 4, 4.0, 1.0, 0.5, 1)
    cam = CameraModel(16, 12, 12.0, 12.0, 7.5, 5.5, k1=-0.01)
    pose = Pose(rotation_from_ypr(0.0, -80.0, 0.0), np.array([3.2, 3.2, 20.0]))
    Renderer(scene, cam, 1).render(pose)
    Renderer(scene, cam, 2).render(pose)
    cast_rays(scene, np.array([[3.2, 3.2, 20.0]]), np.array([[0.0, 0.0, -1.0]]))
    return time.perf_counter() - t
