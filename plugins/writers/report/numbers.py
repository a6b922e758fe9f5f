"""The numbers of ``report.json``: frame counts, bundle-adjustment statistics, residuals,
quality metrics (:mod:`zedmap_gis.metrics`) and product summaries of a run."""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import datetime, timezone
from typing import Any

import numpy as np

from zedmap_gis.errors import ZedmapError
from zedmap_gis.io import json_ready
from zedmap_gis.model import Products, Raster

from ..poses import evaluate_run_markers

RESIDUAL_UNITS = "pixels at the matching resolution"
RESIDUAL_BINS = 40


def cell_size(transform: Any) -> float:
    """Side of a square cell of an affine transform (CRS units, metres)."""
    t = transform
    return float(math.sqrt(abs(t.a * t.e - t.b * t.d)))


def raster_info(r: Raster | None) -> dict[str, Any] | None:
    """Bands, size, dtype, cell (metres), CRS and bounds [xmin, ymin, xmax, ymax] (CRS metres)."""
    if r is None:
        return None
    data = np.asarray(r.data)
    bands, rows, cols = data.shape if data.ndim == 3 else (1, *data.shape)
    t = r.transform
    return {
        "bands": int(bands), "rows": int(rows), "cols": int(cols), "dtype": str(data.dtype),
        "cell": cell_size(t), "crs": r.crs,
        "bounds": [float(t.c), float(t.f + t.e * rows), float(t.c + t.a * cols), float(t.f)],
    }


def residual_norms(products: Products) -> np.ndarray:
    """Reprojection residual norms (pixels at the matching resolution) of every successful window."""
    parts = [np.linalg.norm(np.asarray(w.residuals, dtype=float).reshape(-1, 2), axis=1)
             for w in products.windows if not w.fallback and w.residuals is not None and len(w.residuals)]
    return np.concatenate(parts) if parts else np.zeros(0)


def histogram_top(e: np.ndarray) -> float:
    """Upper end of the residual histogram (pixels): the 99.5th percentile (larger values go to the last bin)."""
    return float(np.quantile(e, 0.995)) or float(e.max()) or 1.0


def bundle_summary(products: Products) -> dict[str, Any]:
    """Per-window BA statistics and their summary over the run."""
    windows = []
    for w in products.windows:
        rec = {"cluster": w.cluster, "frames": sorted(int(i) for i in w.poses), "fixed": list(w.fixed),
               "fallback": bool(w.fallback), "points": int(len(w.points)),
               "anchors": int(len(w.anchors)) if w.anchors is not None else 0, **w.stats.to_dict()}
        windows.append(rec)
    ok = [w for w in products.windows if not w.fallback]
    rf = np.array([w.stats.rmse_final for w in ok], dtype=float)
    ri = np.array([w.stats.rmse_initial for w in ok], dtype=float)
    rf, ri = rf[np.isfinite(rf)], ri[np.isfinite(ri)]
    summary = {
        "windows": len(products.windows),
        "fallback": sum(1 for w in products.windows if w.fallback),
        "converged": sum(1 for w in products.windows if w.stats.converged),
        "rmse_initial_median_px": float(np.median(ri)) if ri.size else None,
        "rmse_final_median_px": float(np.median(rf)) if rf.size else None,
        "rmse_final_max_px": float(rf.max()) if rf.size else None,
        "observations": int(sum(w.stats.n_observations for w in products.windows)),
        "points": int(sum(w.stats.n_points for w in products.windows)),
        "iterations_mean": float(np.mean([w.stats.iterations for w in ok])) if ok else None,
        "seconds": float(sum(w.stats.seconds for w in products.windows)),
        "backends": sorted({w.stats.backend for w in products.windows}),
    }
    return {"summary": summary, "windows": windows}


def residual_summary(e: np.ndarray, bins: int = RESIDUAL_BINS) -> dict[str, Any]:
    """Count, RMSE, median, 95th percentile and max of residual norms (pixels), with a
    histogram up to :func:`histogram_top`."""
    if e.size == 0:
        return {"n": 0, "units": RESIDUAL_UNITS}
    from zedmap_gis.metrics import distance_stats

    top = histogram_top(e)
    counts, edges = np.histogram(np.clip(e, 0, top), bins=bins, range=(0.0, top))
    st = distance_stats(e)
    return {
        "n": st["n"], "units": RESIDUAL_UNITS,
        "rmse": st["rmse"], "median": st["median"], "p95": st["p95"], "max": st["max"],
        "histogram": {"edges": edges.tolist(), "counts": counts.tolist(), "last_bin_includes_above": True},
    }


def count_summary(r: Raster | None) -> dict[str, Any] | None:
    """Cells with at least one fused observation, and the mean / median / max count over them."""
    if r is None:
        return None
    c = np.asarray(r.data, dtype=float)
    c = c[0] if c.ndim == 3 else c
    ok = np.isfinite(c) & (c > 0)
    if r.nodata is not None:
        ok &= c != r.nodata
    if not ok.any():
        return {"cells": 0}
    return {"cells": int(ok.sum()), "mean": float(c[ok].mean()), "median": float(np.median(c[ok])),
            "max": float(c[ok].max())}


def status_counts(products: Products) -> dict[str, int]:
    """Frames per status (see :mod:`zedmap_gis.products.cameras`), in frame order of first appearance."""
    counts: dict[str, int] = {}
    for i in (f.index for f in products.frames):
        s = products.frame_status.get(i, "unused")
        counts[s] = counts.get(s, 0) + 1
    return counts


def quality(
    products: Products, window: int, area: str, markers_path: str | None, min_separation: float,
    log: Callable[..., Any] | None = None,
) -> dict[str, Any]:
    """DSM quality (paper Eq. 5 to 7), the fused-count summary and, with a GCP list at
    ``markers_path``, the marker separation errors (Eq. 4); errors become status records."""
    from zedmap_gis.metrics import dsm_quality

    out: dict[str, Any] = {"dsm": None, "markers": None}
    if products.dsm is not None:
        try:
            out["dsm"] = dsm_quality(products.dsm, window=window, area=area)
        except ZedmapError as exc:
            out["dsm"] = {"status": "error", "message": str(exc)}
    out["dsm_count"] = count_summary(products.dsm_count)
    if markers_path:
        try:
            out["markers"] = evaluate_run_markers(products, markers_path, min_separation=min_separation)
        except ZedmapError as exc:
            out["markers"] = {"status": "error", "message": str(exc)}
            if log is not None:
                log("report_markers_failed", level="warning", message=f"report: markers not evaluated: {exc}")
    else:
        out["markers"] = {"status": "not configured", "message": "set input.markers to a GCP list"}
    return out


def report_numbers(products: Products, residuals: np.ndarray, quality: dict[str, Any]) -> dict[str, Any]:
    """The ``report.json`` document, less its ``figures`` list (not yet JSON-cleaned)."""
    from zedmap_gis import __version__ as zedmap_version

    return {
        "format": "zedmap-report",
        "version": 1,
        "zedmap_version": zedmap_version,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "preview": bool(products.preview),
        "project": products.frame.to_dict(),
        "frames": {
            "total": len(products.frames),
            "posed": len(products.poses),
            "status": status_counts(products),
            "list": [{"index": f.index, "name": f.name, "status": products.frame_status.get(f.index, "unused")}
                     for f in products.frames],
        },
        "clusters": len(products.clusters),
        "timings": products.report.get("timings", {}),
        "bundle_adjustment": {**bundle_summary(products),
                              "final": products.report.get("final_adjustment", {"status": "off"})},
        "residuals": residual_summary(residuals),
        "quality": quality,
        "coverage": products.report.get("coverage"),
        "products": {
            "dsm": raster_info(products.dsm),
            "ortho": raster_info(products.ortho),
            "cloud_points": len(products.cloud) if products.cloud is not None else None,
            "cloud_info": getattr(products.cloud, "info", None) if products.cloud is not None else None,
        },
        "run": {k: v for k, v in products.report.items() if k not in ("timings", "coverage")},
    }


def json_safe(obj: Any) -> Any:
    """``obj`` ready for JSON (:func:`zedmap_gis.io.json_ready`), anything unknown as its string."""
    return json_ready(obj, default=str)
