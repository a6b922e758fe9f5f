"""Alignment of an estimated DSM to a reference: the displacement (and, for ``rigid`` and
``similarity``, the rotation, tilts and scale) of the estimate relative to the reference.

``xyz`` searches the horizontal displacement coarse to fine, minimising the
median absolute deviation of the height difference, then refines it by
Gauss-Newton on the trimmed cells and, for a reference aggregated onto the
estimate's lattice, over every cell, height steps included, under a soft L1
loss (the flat cells alone say little about a horizontal misfit). ``rigid``
then also fits a yaw about the vertical and two small tilts, ``similarity``
a scale as well. Metres and radians; the reference's CRS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .heights import Heights, Sampler, sample
from .statistics import nmad

ALIGN_MODES = ("none", "vertical", "xyz", "rigid", "similarity")
#: The modes that move the estimate horizontally.
MOVING_MODES = ("xyz", "rigid", "similarity")
#: Scale of the soft L1 loss (in cells) of the alignment's last refinement over every cell.
EDGE_LOSS_CELLS = 4.0
#: Gaussian smoothings (cells) of both surfaces for the first passes of that refinement.
SMOOTH_CELLS = (4.0, 2.0, 1.0)


def _mad_cost(sampler: Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, dx: float, dy: float) -> float:
    """Median absolute deviation of the height difference with the estimate moved by -(dx, dy)."""
    d = sampler(x, y, dx, dy) - zr
    d = d[np.isfinite(d)]
    if d.size < max(50, 0.2 * len(zr)):  # too little overlap left
        return float("inf")
    return float(np.median(np.abs(d - np.median(d))))


def _search_shift(
    sampler: Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, max_shift: float, cell: float,
    coarse_cells: int = 20_000,
) -> tuple[float, float, int]:
    """Horizontal displacement (dx, dy) of the estimate minimising the MAD of the height
    difference: grid search within ``max_shift`` (coarse grid on a subset of the cells),
    refined by grids of a quarter of the step down to half a cell. Returns (dx, dy, evaluations)."""
    stride = max(1, len(x) // coarse_cells)
    xs, ys, zs = x[::stride], y[::stride], zr[::stride]
    best = (0.0, 0.0)
    step = max(cell, max_shift / 8.0)
    radius = max_shift
    n_eval = 0
    first = True
    while True:
        px, py, pz = (xs, ys, zs) if first else (x, y, zr)
        n = int(math.ceil(radius / step - 1e-9))
        cx, cy = best
        best_cost = _mad_cost(sampler, px, py, pz, cx, cy)
        n_eval += 1
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                dx, dy = cx + i * step, cy + j * step
                if math.hypot(dx, dy) > max_shift + 1e-9 or (i == 0 and j == 0):
                    continue
                c = _mad_cost(sampler, px, py, pz, dx, dy)
                n_eval += 1
                if c < best_cost:
                    best_cost, best = c, (dx, dy)
        first = False
        if step <= cell / 2.0:
            break
        radius = step
        step = max(step / 4.0, cell / 2.0)
    return best[0], best[1], n_eval


def _refine_shift(
    sampler: Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, dx: float, dy: float, cell: float,
    iterations: int = 15,
) -> tuple[float, float, int]:
    """Gauss-Newton on ``est(x + dx, y + dy) - ref - dz`` with trimmed residuals (|r| <= 3 NMAD)."""
    h = cell / 2.0
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007
        z0 = sampler(x, y, dx, dy)
        gx = (sampler(x, y, dx + h, dy) - sampler(x, y, dx - h, dy)) / (2 * h)
        gy = (sampler(x, y, dx, dy + h) - sampler(x, y, dx, dy - h)) / (2 * h)
        r = z0 - zr
        ok = np.isfinite(r) & np.isfinite(gx) & np.isfinite(gy)
        if ok.sum() < 50:
            break
        r, gx, gy = r[ok], gx[ok], gy[ok]
        med = np.median(r)
        s = max(nmad(r), 1e-6)
        keep = np.abs(r - med) <= 3.0 * s
        if keep.sum() < 50:
            break
        A = np.column_stack([gx[keep], gy[keep], -np.ones(int(keep.sum()))])
        try:
            step = np.linalg.lstsq(A, -(r[keep]), rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        step_xy = np.clip(step[:2], -cell, cell)  # stay in the basin the grid search found
        dx, dy = dx + float(step_xy[0]), dy + float(step_xy[1])
        if math.hypot(*step_xy) < 1e-4 * cell:
            break
    return dx, dy, it


def _refine_shift_all_cells(
    sampler: Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray, dx: float, dy: float, cell: float,
) -> tuple[float, float, int]:
    """The shift refined over every cell, height steps included (soft L1 loss of
    :data:`EDGE_LOSS_CELLS` cells on ``est(x + dx, y + dy) - ref - dz``; metres)."""
    from scipy.optimize import least_squares

    stride = max(1, len(x) // 20_000)
    xs, ys, zs = x[::stride], y[::stride], zr[::stride]
    d0 = sampler(xs, ys, dx, dy) - zs
    ok = np.isfinite(d0)
    if ok.sum() < 100:
        return dx, dy, 0
    xs, ys, zs = xs[ok], ys[ok], zs[ok]

    def fun(q: np.ndarray) -> np.ndarray:
        r = sampler(xs, ys, q[0], q[1]) - zs - q[2]
        return np.where(np.isfinite(r), r, 0.0)

    q0 = np.array([dx, dy, float(np.median(d0[ok]))])
    sol = least_squares(fun, q0, loss="soft_l1", f_scale=EDGE_LOSS_CELLS * cell, method="trf",
                        diff_step=(cell / 4) / np.maximum(np.abs(q0), 1.0), max_nfev=100)
    return float(sol.x[0]), float(sol.x[1]), int(sol.nfev)


class Similarity2p5:
    """Maps reference cells into the estimate: rotation about z (+ tilts, scale, shift).

    For a reference point (x, y, z) with ``u, v = x - cx, y - cy``:
    ``x' = cx + s (cos a u - sin a v) + dx``, ``y' = cy + s (sin a u + cos a v) + dy``,
    and the estimate is expected at height ``zc + s (z - zc) + dz + tx u + ty v``.
    Parameters ``p = (dx, dy, dz, a, tx, ty, log s)`` (metres, radians).
    """

    def __init__(self, cx: float, cy: float, zc: float) -> None:
        self.cx, self.cy, self.zc = cx, cy, zc

    def moved(self, p: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, ...]:
        """Reference points (x, y, z) where, and how high, the estimate expects them
        (without the vertical shift ``dz``, which the comparison removes as a median)."""
        a, tx, ty, ls = p[3], p[4], p[5], p[6]
        s = math.exp(ls)
        u, v = x - self.cx, y - self.cy
        xe = self.cx + s * (math.cos(a) * u - math.sin(a) * v) + p[0]
        ye = self.cy + s * (math.sin(a) * u + math.cos(a) * v) + p[1]
        return xe, ye, self.zc + s * (z - self.zc) + tx * u + ty * v

    def residual(self, sampler: Sampler, p: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        xe, ye, pred = self.moved(p, x, y, z)
        return sampler(xe, ye) - (pred + p[2])



def _fit_similarity(
    sampler: Sampler, x: np.ndarray, y: np.ndarray, z: np.ndarray, dx: float, dy: float, dz: float,
    with_scale: bool, cell: float, samples: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    reference: Heights | None = None,
) -> tuple[np.ndarray, Similarity2p5, int]:
    """Robust fit of the rotation/tilt/scale/shift that maps the reference onto the estimate
    (reference cells ``x, y, z``; with ``samples``, a last refinement over every one of
    them, height steps included, first on both surfaces smoothed (the ``reference``
    grid the samples come from), then on the surfaces themselves)."""
    from scipy.optimize import least_squares

    model = Similarity2p5(float(np.mean(x)), float(np.mean(y)), float(np.median(z)))
    p = np.array([dx, dy, dz, 0.0, 0.0, 0.0, 0.0])
    n_fev = 0
    # Coarse-to-fine search of the rotation about z with the shift (the MAD cost has
    # local minima at building edges that a gradient method would stop in).
    stride = max(1, len(x) // 5_000)
    xs0, ys0, zs0 = x[::stride], y[::stride], z[::stride]

    def mad(q: np.ndarray) -> float:
        r = model.residual(sampler, q, xs0, ys0, zs0)
        r = r[np.isfinite(r)]
        if r.size < max(50, 0.2 * len(zs0)):
            return float("inf")
        return float(np.median(np.abs(r - np.median(r))))

    def scan(center: np.ndarray, angles: np.ndarray, shifts: np.ndarray) -> tuple[np.ndarray, float, int]:
        best, cost, n = center, mad(center), 1
        for a in angles:
            for ddx in shifts:
                for ddy in shifts:
                    q = center.copy()
                    q[0] += ddx
                    q[1] += ddy
                    q[3] += math.radians(a)
                    c = mad(q)
                    n += 1
                    if c < cost:
                        best, cost = q, c
        return best, cost, n

    best, _, n = scan(p, np.arange(-3.0, 3.01, 0.5), np.arange(-1.0, 1.01, 0.5))
    n_fev += n
    # Joint finer scans (angle and shift are coupled through the rotation centre).
    for a_half, a_step, s_half, s_step in ((0.5, 0.1, 0.4, 0.1), (0.1, 0.025, 0.1, 0.025)):
        best, _, n = scan(best, np.arange(-a_half, a_half + 1e-9, a_step),
                                  np.arange(-s_half, s_half + 1e-9, s_step))
        n_fev += n
    p = best
    free = [0, 1, 2, 3, 4, 5] + ([6] if with_scale else [])
    stride = max(1, len(x) // 10_000)
    x, y, z = x[::stride], y[::stride], z[::stride]
    for _ in range(2):  # re-trim around the current solution
        r0 = model.residual(sampler, p, x, y, z)
        ok = np.isfinite(r0)
        if ok.sum() < 100:
            break
        s = max(nmad(r0[ok]), cell / 10.0)
        keep = ok & (np.abs(r0 - np.median(r0[ok])) <= 3.0 * s)
        xs, ys, zs = x[keep], y[keep], z[keep]

        def fun(q: np.ndarray, xs=xs, ys=ys, zs=zs, s=s) -> np.ndarray:
            full = p.copy()
            full[free] = q
            r = model.residual(sampler, full, xs, ys, zs)
            return np.where(np.isfinite(r), r, 3.0 * s)

        sol = least_squares(fun, p[free], loss="soft_l1", f_scale=s, method="trf",
                            diff_step=np.array([cell / 4, cell / 4, cell / 4, 1e-4, 1e-5, 1e-5, 1e-5][: len(free)])
                            / np.maximum(np.abs(p[free]), 1.0), max_nfev=200)
        n_fev += int(sol.nfev)
        p[free] = sol.x
    # Last, every cell (edges included) under a soft L1 loss: the trimmed fit above keeps
    # the flat cells, where a horizontal misfit costs little height, and leaves out the
    # height steps, where it costs most (on a nearly flat block it can miss by a cell).
    if samples is None:
        return p, model, n_fev
    stride = max(1, len(samples[0]) // 20_000)
    xs, ys, zs = (a[::stride] for a in samples)
    # Smoothed first (the steps become slopes: a smooth cost a gradient method can follow
    # over several cells), then sharp.
    stages: list[tuple[Sampler, np.ndarray]] = []
    if reference is not None:
        for sigma in SMOOTH_CELLS:
            est_b = sampler.est.blurred(sigma)
            smp = Sampler(est_b, est_b.crs, "bilinear")  # same CRS: the reference was aggregated
            ref_b = reference.blurred(sigma)
            stages.append((smp, sample(ref_b.z, ref_b.valid, ref_b.transform, xs, ys)))
    stages.append((sampler, zs))
    for smp, zz in stages:
        ok = np.isfinite(model.residual(smp, p, xs, ys, zz))
        if ok.sum() < 100:
            continue
        xo, yo, zo = xs[ok], ys[ok], zz[ok]

        def fun_all(q: np.ndarray, smp=smp, xo=xo, yo=yo, zo=zo) -> np.ndarray:
            full = p.copy()
            full[free] = q
            r = model.residual(smp, full, xo, yo, zo)
            return np.where(np.isfinite(r), r, 0.0)

        sol = least_squares(fun_all, p[free], loss="soft_l1", f_scale=EDGE_LOSS_CELLS * cell, method="trf",
                            diff_step=np.array([cell / 4, cell / 4, cell / 4, 1e-4, 1e-5, 1e-5, 1e-5][: len(free)])
                            / np.maximum(np.abs(p[free]), 1.0), max_nfev=200)
        n_fev += int(sol.nfev)
        p[free] = sol.x
    return p, model, n_fev


@dataclass
class Alignment:
    """The estimate's displacement relative to the reference (estimate minus reference).

    ``dx, dy`` metres; ``similarity`` and its parameters ``params`` (see
    :class:`Similarity2p5`) for ``rigid`` / ``similarity``; ``search`` the
    search's own figures for the report (empty without a search).
    """

    dx: float = 0.0
    dy: float = 0.0
    similarity: Similarity2p5 | None = None
    params: np.ndarray = field(default_factory=lambda: np.zeros(7))
    search: dict[str, Any] = field(default_factory=dict)

    def move(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference samples (x, y, z) moved to where the aligned estimate expects them."""
        if self.similarity is not None:
            return self.similarity.moved(self.params, x, y, z)
        return x + self.dx, y + self.dy, z

    def difference(self, sampler: Sampler, x: np.ndarray, y: np.ndarray, zr: np.ndarray) -> np.ndarray:
        """Aligned estimate minus reference heights ``zr`` at reference points (x, y), the
        vertical offset not removed (metres, NaN where the estimate has none)."""
        if self.similarity is None:
            return sampler(x, y, self.dx, self.dy) - zr
        return self.similarity.residual(sampler, self.params, x, y, zr) + self.params[2]


def search_alignment(
    sampler: Sampler, ref: Heights, in_area: np.ndarray, align: str, max_shift: float,
    max_search_cells: int, aggregated: bool,
) -> Alignment:
    """Search the ``align`` mode's transform (one of :data:`MOVING_MODES`) on at most
    ``max_search_cells`` valid reference cells (those in the estimate's surveyed area
    ``in_area`` if any; deterministic stride), the shift within ``max_shift`` metres.
    ``aggregated``: the reference lies on the estimate's lattice, so the last refinement
    over every cell, height steps included, can compare cells of the same lattice
    (elsewhere the interpolation across a step shifts it by a phase all edges share)."""
    ri, ci = np.nonzero(ref.valid & in_area)
    if len(ri) == 0:
        ri, ci = np.nonzero(ref.valid)
    stride = max(1, int(math.ceil(len(ri) / max_search_cells)))
    ri, ci = ri[::stride], ci[::stride]
    x, y = ref.centres(ri, ci)
    zr = ref.z[ri, ci]
    cell = max(sampler.est.cell, ref.cell)
    edge_samples = (x, y, zr) if aggregated else None
    dx, dy, n_eval = _search_shift(sampler, x, y, zr, float(max_shift), cell)
    gx, gy = dx, dy
    dx, dy, n_gn = _refine_shift(sampler, x, y, zr, dx, dy, cell)
    if _mad_cost(sampler, x, y, zr, dx, dy) > _mad_cost(sampler, x, y, zr, gx, gy):
        dx, dy = gx, gy  # the refinement did not help (flat or noisy surface)
    if align == "xyz" and edge_samples is not None:
        dx, dy, n_all = _refine_shift_all_cells(sampler, *edge_samples, dx, dy, cell)
        n_gn += n_all
    search = {"max_shift": float(max_shift), "cells_used": int(len(ri)), "grid_evaluations": n_eval,
              "refine_iterations": n_gn,
              "at_limit": bool(math.hypot(dx, dy) > max_shift - cell)}
    if align not in ("rigid", "similarity"):
        return Alignment(dx, dy, search=search)
    d0 = sampler(x, y, dx, dy) - zr
    dz0 = float(np.nanmedian(d0))
    p_sim, sim, n_fev = _fit_similarity(sampler, x, y, zr, dx, dy, dz0, align == "similarity", cell,
                                        samples=edge_samples, reference=ref if aggregated else None)
    search.update(rotation_deg=math.degrees(p_sim[3]), tilt_x=float(p_sim[4]), tilt_y=float(p_sim[5]),
                  scale=math.exp(p_sim[6]), fit_evaluations=n_fev)
    return Alignment(float(p_sim[0]), float(p_sim[1]), sim, p_sim, search)
