"""Comparison of an estimated DSM with a reference DSM (:func:`compare_dsm`).

A reference finer than the estimate is first aggregated onto the estimate's
lattice with the DSM's own max-per-cell rule, its cells taken as surface
samples at their centres or, for a height field of flat-topped columns such
as the simulator's scene, as columns that count in every cell they overlap
(:func:`~zedmap_gis.metrics.reference.reference_surface`). The alignment is
searched with the estimate sampled at the reference's cell centres (bilinear
or nearest, in the reference CRS; :mod:`.alignment`); the statistics are then
taken on the estimate's own cells, the fine reference moved by the alignment
and aggregated there (no interpolation across height steps: a flawless DSM
scores zero), or, for a reference that is not finer, at the reference's
cells. The height difference is ``d = estimate - reference`` on cells valid
in both. Alignment ``none`` reports ``d`` as is, ``vertical`` removes the
median of ``d`` (the estimate's vertical offset, reported), ``xyz``,
``rigid`` and ``similarity`` also search the estimate's horizontal
displacement (and rotation, tilts, scale): the shape of a
GNSS-georeferenced surface is then compared with the reference without the
georeferencing error (which GNSS noise bounds, and which is reported). The
offset is always reported as the displacement of the estimate relative to
the reference (estimate minus reference, metres), next to the raw and the
aligned RMSE / NMAD. Completeness = reference cells valid in both / valid
reference cells inside the estimate's surveyed area (its convex hull by
default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ZedmapError
from ..model import Raster
from .alignment import ALIGN_MODES, MOVING_MODES, Alignment, search_alignment
from .heights import Heights, Sampler, same_crs
from .masks import hull_polygon, polygon_mask
from .reference import aggregate_max, reference_on_grid, reference_surface
from .statistics import error_by_step_distance, error_stats


def compare_dsm(
    estimate: Raster,
    reference: Raster,
    align: str = "vertical",
    resampling: str = "bilinear",
    area: str | Any = "hull",
    max_shift: float = 10.0,
    max_search_cells: int = 50_000,
    chunk_rows: int = 512,
    aggregate_reference: bool = True,
    difference: list[Raster] | None = None,
    cells: str = "auto",
    surface: str = "auto",
) -> dict[str, Any]:
    """Height difference ``estimate - reference`` on the reference grid (metres).

    ``align``: ``none``, ``vertical`` (remove the median offset) or ``xyz``
    (also the horizontal displacement, searched within ``max_shift`` metres
    on at most ``max_search_cells`` reference cells, deterministic stride).
    A reference finer than the estimate (cells under two thirds of the
    estimate's) is first aggregated to the estimate's cell size with the DSM's
    max-per-cell rule (:func:`~zedmap_gis.metrics.reference.aggregate_max`; ``aggregate_reference=False``
    compares at the reference's own cells, where every building edge of the
    coarser estimate is spread over several reference cells). ``cells``
    says on which cells the statistics are taken: ``"auto"`` (default) on the
    estimate's own cells whenever the reference was aggregated, else on the
    reference's; ``"reference"`` always on the reference's. On the
    estimate's cells the fine reference is moved by the alignment found and
    rasterised onto the estimate's grid with the max-per-cell rule, so no
    cell is interpolated across a height step and a flawless DSM scores zero;
    on the reference's cells the estimate is resampled (``resampling``) at the
    reference's cell centres. ``surface`` says what the fine reference's
    cells stand for when they are aggregated (:func:`~zedmap_gis.metrics.reference.reference_surface`):
    ``"points"``, surface samples at their centres, or ``"columns"``,
    flat-topped columns over their whole area, whose tops count in every
    coarser cell they overlap (the simulator's scene: there it is the exact
    highest point of each cell; with points, a roof that overlaps a cell by
    less than half a reference cell would count as missing from it);
    ``"auto"`` (default) reads the reference's tag.
    The alignment itself is always searched on the reference's cells. When a list is
    given as ``difference``, the aligned height difference (estimate minus
    reference, metres, NaN where not both) on the comparison grid is appended
    to it as a :class:`Raster`.
    ``area`` is the estimate's surveyed area for completeness: ``"hull"``
    (convex hull of its valid cells), ``"extent"`` (its raster extent) or a
    shapely polygon in the estimate's CRS.

    Returns ``offset`` (dx, dy, dz of the estimate relative to the reference,
    metres; zeros for what the alignment did not estimate), ``raw`` and
    ``aligned`` error statistics (see :func:`~zedmap_gis.metrics.statistics.error_stats`), ``completeness``
    (0 to 1) with its counts, and the settings; on the estimate's cells also
    ``by_step_distance`` (:func:`~zedmap_gis.metrics.statistics.error_by_step_distance`: the aligned
    differences on cells on a height step of the reference, on the next cells,
    and farther).
    """
    if align not in ALIGN_MODES:
        raise ZedmapError(f"alignment must be one of {', '.join(ALIGN_MODES)}, not {align!r}")
    est = Heights.of(estimate)
    ref = Heights.of(reference)
    surface = reference_surface(reference, surface)
    if cells not in ("auto", "reference"):
        raise ZedmapError(f"cells must be auto or reference, not {cells!r}")
    fine = reference
    aggregated = bool(aggregate_reference and same_crs(estimate.crs, reference.crs) and ref.cell < est.cell / 1.5)
    if aggregated:
        reference = aggregate_max(reference, est.cell, like=estimate, surface=surface)
        ref = Heights.of(reference)
    if not est.valid.any():
        raise ZedmapError("the estimated DSM has no valid cells")
    if not ref.valid.any():
        raise ZedmapError("the reference DSM has no valid cells")
    sampler = Sampler(est, ref.crs, resampling)
    poly = _surveyed_area(estimate, est, area)
    if sampler.transformer is not None:
        poly = _to_crs(poly, est.crs, ref.crs, ref.cell * 10)
    in_area = polygon_mask(poly, ref.transform, ref.z.shape)
    zest = _sample_at_cells(sampler, ref, chunk_rows)
    both = ref.valid & np.isfinite(zest)
    if not both.any():
        raise ZedmapError("the estimated and reference DSMs do not overlap")

    et = estimate.transform
    on_estimate = cells == "auto" and aggregated and et.b == 0 and et.d == 0 and et.e == -et.a
    alignment = Alignment()
    if align in MOVING_MODES:
        alignment = search_alignment(sampler, ref, in_area, align, max_shift, max_search_cells, aggregated)
    if on_estimate:
        diff = _on_estimate_cells(estimate, est, fine, poly, align, alignment, surface)
    else:
        diff = _on_reference_cells(sampler, ref, zest, both, in_area, align, alignment, chunk_rows)
    dz = float(np.median(diff.shifted)) if align != "none" else 0.0
    if difference is not None:
        t_out = estimate.transform if on_estimate else reference.transform
        difference.append(Raster((diff.grid - dz).astype(np.float32)[None], t_out, reference.crs, float("nan")))
    out: dict[str, Any] = {
        "align": align,
        "resampling": resampling,
        "offset": {"dx": alignment.dx, "dy": alignment.dy, "dz": dz},
        "offset_convention": "estimate minus reference (m); aligned = estimate moved by -offset",
        "raw": error_stats(diff.raw),
        "aligned": error_stats(diff.shifted - dz),
        "completeness": diff.n_both_area / diff.n_ref_area if diff.n_ref_area else float("nan"),
        "n_reference_in_area": diff.n_ref_area,
        "n_both_in_area": diff.n_both_area,
        "n_compared": int(diff.raw.size),
        "reference_cell": ref.cell,
        "estimate_cell": est.cell,
        "reference_aggregated": aggregated,
        "reference_surface": surface,
        "cells": "estimate" if on_estimate else "reference",
        "area": _area_words(area),
    }
    if alignment.search:
        out["search"] = alignment.search
    if diff.reference is not None:
        out["by_step_distance"] = error_by_step_distance(diff.grid - dz, diff.reference)
    return out


@dataclass
class _Differences:
    """Height differences estimate minus reference (metres) on the comparison's cells."""

    raw: np.ndarray  # before the alignment, on the cells valid in both (1-D)
    shifted: np.ndarray  # after the horizontal alignment, vertical offset not removed (1-D)
    grid: np.ndarray  # ``shifted`` on the comparison grid, NaN where not both
    n_ref_area: int  # valid reference cells in the estimate's surveyed area
    n_both_area: int  # of which valid in both
    reference: np.ndarray | None = None  # the aligned reference on the estimate's cells


def _surveyed_area(estimate: Raster, est: Heights, area: str | Any) -> Any:
    """The estimate's surveyed area as a shapely polygon in its CRS (metres)."""
    from shapely.geometry import box

    if not isinstance(area, str):
        return area
    if area == "hull":
        return hull_polygon(estimate)
    if area == "extent":
        t = estimate.transform
        rows, cols = est.z.shape
        xs = [t.c, t.c + t.a * cols]
        ys = [t.f, t.f + t.e * rows]
        return box(min(xs), min(ys), max(xs), max(ys))
    raise ZedmapError(f"area must be hull, extent or a polygon, not {area!r}")


def _area_words(area: str | Any) -> str:
    if isinstance(area, str) and area == "hull":
        return "convex hull of the estimate's valid cells"
    return "estimate's raster extent" if isinstance(area, str) else "given polygon"


def _to_crs(poly: Any, src: str | None, dst: str | None, segment: float) -> Any:
    """A polygon moved from CRS ``src`` to ``dst``, its edges first cut to ``segment`` metres."""
    import shapely
    from pyproj import Transformer

    back = Transformer.from_crs(src, dst, always_xy=True)
    return shapely.transform(poly.segmentize(segment),
                             lambda xy: np.column_stack(back.transform(xy[:, 0], xy[:, 1])))


def _sample_at_cells(sampler: Sampler, ref: Heights, chunk_rows: int) -> np.ndarray:
    """The estimate at every reference cell centre (row chunks bound the memory)."""
    rows, cols = ref.z.shape
    zest = np.full(ref.z.shape, np.nan)
    cc = np.arange(cols)
    for r0 in range(0, rows, chunk_rows):
        r1 = min(rows, r0 + chunk_rows)
        rr, ccg = np.meshgrid(np.arange(r0, r1), cc, indexing="ij")
        x, y = ref.centres(rr, ccg)
        zest[r0:r1] = sampler(x, y)
    return zest


def _on_reference_cells(
    sampler: Sampler, ref: Heights, zest: np.ndarray, both: np.ndarray, in_area: np.ndarray, align: str,
    alignment: Alignment, chunk_rows: int,
) -> _Differences:
    """The differences at the reference's cells: the estimate resampled there, after a
    horizontal alignment resampled again with the transform found."""
    d_raw = zest[both] - ref.z[both]
    n_ref_area = int((ref.valid & in_area).sum())
    n_both_area = int((both & in_area).sum())
    if align not in MOVING_MODES:
        return _Differences(d_raw, d_raw, np.where(both, zest - ref.z, np.nan), n_ref_area, n_both_area)
    rows, cols = ref.z.shape
    cc = np.arange(cols)
    d_grid = np.full(ref.z.shape, np.nan)
    for r0 in range(0, rows, chunk_rows):
        r1 = min(rows, r0 + chunk_rows)
        rr, ccg = np.meshgrid(np.arange(r0, r1), cc, indexing="ij")
        x, y = ref.centres(rr, ccg)
        d_grid[r0:r1] = alignment.difference(sampler, x, y, ref.z[r0:r1])
    both_s = ref.valid & np.isfinite(d_grid)
    return _Differences(d_raw, d_grid[both_s], d_grid, n_ref_area, n_both_area)


def _on_estimate_cells(
    estimate: Raster, est: Heights, fine: Raster, poly: Any, align: str, alignment: Alignment, surface: str,
) -> _Differences:
    """The differences on the estimate's own cells: the fine reference, moved by the
    alignment found, rasterised there with the max-per-cell rule (no interpolation)."""
    from ..products.grid import Grid

    grid = Grid.from_transform(estimate.transform, est.z.shape)
    zr_raw = reference_on_grid(fine, grid, surface=surface)
    zr = zr_raw if align in ("none", "vertical") else reference_on_grid(fine, grid, alignment.move, surface)
    in_area = polygon_mask(poly, est.transform, est.z.shape)
    d_raw = (est.z - zr_raw)[est.valid & np.isfinite(zr_raw)]
    ref_valid = np.isfinite(zr)
    both = est.valid & ref_valid
    if not both.any():
        raise ZedmapError("the estimated and reference DSMs do not overlap")
    d_grid = est.z - zr  # NaN where either has no height
    return _Differences(d_raw, d_grid[both], d_grid, int((ref_valid & in_area).sum()),
                        int((both & in_area).sum()), zr)
