"""DSM quality on one DSM (paper Eq. 5 to 7), heights in metres.

* coverage (Eq. 5) = valid cells / cells of the surveyed area. The surveyed
  area (parameter ``area``) is ``"hull"`` (default: cells whose centre lies in
  the convex hull of the valid cells, so holes inside the surveyed block
  count as missing and the empty corners of a north-up grid do not),
  ``"extent"`` (every cell of the raster) or a boolean mask / shapely polygon
  in the raster's CRS.
* global standard deviation (Eq. 6) = population standard deviation
  (``ddof = 0``) of the valid heights.
* NMAD = 1.4826 * median(|h - median(h)|) of the valid heights.
* mean local standard deviation (Eq. 7) = mean over valid cells of the
  population standard deviation of the valid heights in the ``k x k`` window
  centred on the cell (cells beyond the raster border count as invalid); a
  window enters only when it holds at least ``min_valid`` valid cells
  (default: more than half of the window).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model import Raster
from .heights import heights_of
from .masks import area_mask, local_std
from .statistics import nmad


def dsm_quality(
    dsm: Raster | np.ndarray,
    window: int = 3,
    area: str | np.ndarray | Any = "hull",
    nodata: float | None = None,
    min_valid: int | None = None,
) -> dict[str, Any]:
    """Paper Eq. 5 to 7 on one DSM (heights in metres); see the module docstring.

    Returns a JSON-ready dict: ``coverage`` (fraction, 0 to 1), ``n_valid``,
    ``n_area`` (cells of the surveyed area), ``area`` (which denominator),
    ``std``, ``nmad``, ``mean``, ``median``, ``min``, ``max`` (metres),
    ``mean_local_std`` (metres) over ``n_local`` cells with window ``window``,
    ``cell_size`` (metres, when the raster has a transform).
    """
    z, valid = heights_of(dsm, nodata)
    transform = dsm.transform if isinstance(dsm, Raster) else None
    mask, area_desc = area_mask(valid, area, transform)
    n_area = int(mask.sum())
    n_valid_area = int((valid & mask).sum())
    h = z[valid]
    ls = local_std(z, valid, window, min_valid)
    ls_ok = np.isfinite(ls)
    nan = float("nan")
    out: dict[str, Any] = {
        "coverage": n_valid_area / n_area if n_area else nan,
        "n_valid": int(valid.sum()),
        "n_area": n_area,
        "n_cells": int(valid.size),
        "area": area_desc,
        "std": float(h.std()) if h.size else nan,
        "nmad": nmad(h),
        "mean": float(h.mean()) if h.size else nan,
        "median": float(np.median(h)) if h.size else nan,
        "min": float(h.min()) if h.size else nan,
        "max": float(h.max()) if h.size else nan,
        "window": int(window),
        "mean_local_std": float(ls[ls_ok].mean()) if ls_ok.any() else nan,
        "n_local": int(ls_ok.sum()),
    }
    if transform is not None:
        out["cell_size"] = float(math.sqrt(abs(transform.a * transform.e - transform.b * transform.d)))
    return out

