"""``report``: ``report.json`` and a self-contained ``report.html`` for a run.

Contents (both files): per-stage timings (``products.report["timings"]``),
bundle-adjustment statistics per window and over the run, the reprojection
residuals, the quality metrics of :mod:`zedmap_gis.metrics` computed from the
products (paper Eq. 5 to 7 on the DSM always; marker separation errors,
Eq. 4, when ``input.markers`` names a GCP list), the run's other report
entries (georeferencing, fusion...), and, in the HTML, pictures made with
matplotlib's Agg backend and embedded as base64 PNGs: DSM hillshade, ortho
preview, flight track with footprints, residual histogram and stage timings.
"""

from __future__ import annotations

import base64
import html
import io
import logging
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from zedmap_gis.errors import ZedmapError
from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.io.atomic import _clean, write_json_atomic, write_text_atomic
from zedmap_gis.model import Products, Raster
from zedmap_gis.stages import Implementation, WriterParams

logger = logging.getLogger("zedmap_gis")


@dataclass
class ReportParams(WriterParams):
    """Report writer. ``window`` the local-std window (cells, odd); ``area`` the coverage
    denominator (``hull`` or ``extent``); ``min_separation`` marker pairs closer than this
    (metres) are left out of relative errors; ``figure_px`` the largest side of raster
    previews (pixels); ``figures`` false leaves the pictures out."""

    window: int = 3
    area: str = "hull"
    min_separation: float = 1.0
    figure_px: int = 1000
    figures: bool = True


# --------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------
def _raster_info(r: Raster | None) -> dict[str, Any] | None:
    if r is None:
        return None
    data = np.asarray(r.data)
    bands, rows, cols = data.shape if data.ndim == 3 else (1, *data.shape)
    t = r.transform
    return {
        "bands": int(bands), "rows": int(rows), "cols": int(cols), "dtype": str(data.dtype),
        "cell": float(math.sqrt(abs(t.a * t.e - t.b * t.d))), "crs": r.crs,
        "bounds": [float(t.c), float(t.f + t.e * rows), float(t.c + t.a * cols), float(t.f)],
    }


def residual_norms(products: Products) -> np.ndarray:
    """Reprojection residual norms (pixels at the matching resolution) of every successful window."""
    parts = [np.linalg.norm(np.asarray(w.residuals, dtype=float).reshape(-1, 2), axis=1)
             for w in products.windows if not w.fallback and w.residuals is not None and len(w.residuals)]
    return np.concatenate(parts) if parts else np.zeros(0)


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


def residual_summary(e: np.ndarray, bins: int = 40) -> dict[str, Any]:
    """Counts and quantiles of residual norms (pixels), with a histogram up to the 99.5th percentile."""
    if e.size == 0:
        return {"n": 0, "units": "pixels at the matching resolution"}
    top = float(np.quantile(e, 0.995)) or float(e.max()) or 1.0
    counts, edges = np.histogram(np.clip(e, 0, top), bins=bins, range=(0.0, top))
    return {
        "n": int(e.size), "units": "pixels at the matching resolution",
        "rmse": float(np.sqrt(np.mean(e * e))), "median": float(np.median(e)),
        "p95": float(np.quantile(e, 0.95)), "max": float(e.max()),
        "histogram": {"edges": edges.tolist(), "counts": counts.tolist(), "last_bin_includes_above": True},
    }


def _count_summary(r: Raster | None) -> dict[str, Any] | None:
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


def _json_safe(obj: Any) -> Any:
    """Like the atomic writer's cleaning, but anything unknown becomes its string."""
    obj = _clean(obj)
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


# --------------------------------------------------------------------------
# Figures (matplotlib, Agg, no pyplot state)
# --------------------------------------------------------------------------
def _png(fig: Any) -> str:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _stride(rows: int, cols: int, max_px: int) -> int:
    return max(1, int(math.ceil(max(rows, cols) / max_px)))


def _extent(r: Raster, rows: int, cols: int) -> list[float]:
    t = r.transform
    return [t.c, t.c + t.a * cols, t.f + t.e * rows, t.f]


def fig_hillshade(dsm: Raster, max_px: int) -> str:
    """DSM hillshade blended with a height colour ramp, nodata transparent."""
    from matplotlib import colormaps
    from matplotlib.colors import LightSource, Normalize
    from matplotlib.figure import Figure

    from zedmap_gis.metrics.dsm import heights_of

    z, valid = heights_of(dsm)
    rows, cols = z.shape
    s = _stride(rows, cols, max_px)
    zs, vs = z[::s, ::s], valid[::s, ::s]
    t = dsm.transform
    cell = math.sqrt(abs(t.a * t.e - t.b * t.d)) * s
    lo, hi = (np.quantile(zs[vs], [0.01, 0.99]) if vs.any() else (0.0, 1.0))
    if hi <= lo:
        hi = lo + 1.0
    filled = np.where(vs, zs, float(np.median(zs[vs])) if vs.any() else 0.0)
    ls = LightSource(azdeg=315, altdeg=45)
    rgb = ls.shade(filled, cmap=colormaps["terrain"], norm=Normalize(lo, hi), blend_mode="overlay",
                   vert_exag=1.0, dx=cell, dy=cell)
    rgb[..., 3] = vs.astype(float)
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    ax.imshow(rgb, extent=_extent(dsm, rows, cols), interpolation="nearest")
    from matplotlib.cm import ScalarMappable

    sm = ScalarMappable(norm=Normalize(lo, hi), cmap=colormaps["terrain"])
    fig.colorbar(sm, ax=ax, label="height (m)", shrink=0.8)
    ax.set_title("DSM hillshade")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(axis="x", labelrotation=30)
    return _png(fig)


def fig_ortho(ortho: Raster, max_px: int) -> str:
    """RGB(A) preview of the true ortho."""
    from matplotlib.figure import Figure

    data = np.asarray(ortho.data)
    if data.ndim == 2:
        data = data[None]
    bands, rows, cols = data.shape
    s = _stride(rows, cols, max_px)
    d = data[:, ::s, ::s]
    if bands >= 3:
        img = np.moveaxis(d[:3], 0, -1)
    else:
        img = np.repeat(np.moveaxis(d[:1], 0, -1), 3, axis=-1)
    if img.dtype != np.uint8:
        f = img.astype(float)
        ok = np.isfinite(f)
        hi = float(np.quantile(f[ok], 0.99)) if ok.any() else 1.0
        img = np.clip(np.nan_to_num(f) / max(hi, 1e-9) * 255, 0, 255).astype(np.uint8)
    alpha = np.full(img.shape[:2], 255, np.uint8)
    if bands >= 4:
        alpha = d[3].astype(np.uint8) if d.dtype == np.uint8 else (d[3] > 0).astype(np.uint8) * 255
    elif ortho.nodata is not None:
        alpha[np.all(d[:3] == ortho.nodata, axis=0)] = 0
    rgba = np.dstack([img, alpha])
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    ax.imshow(rgba, extent=_extent(ortho, rows, cols), interpolation="nearest")
    ax.set_title("true ortho")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(axis="x", labelrotation=30)
    return _png(fig)


STATUS_COLOURS = {"anchor": "tab:blue", "window": "tab:green", "localized": "tab:purple",
                  "fallback": "tab:red", "member": "tab:orange", "unused": "tab:gray"}


def _footprints(products: Products) -> dict[int, Any]:
    fps = dict(getattr(products, "footprints", {}) or {})
    for c in products.clusters:
        for i, fp in c.footprints.items():
            fps.setdefault(i, fp)
    return fps


def fig_track(products: Products, markers: dict[str, Any] | None) -> str | None:
    """Camera centres along the flight, their footprints, the DSM extent and markers (CRS metres)."""
    from matplotlib.figure import Figure

    lf = products.frame
    origin = np.asarray(lf.origin, dtype=float)
    frames = {f.index: f for f in products.frames}
    ids = sorted(set(frames) | set(products.poses))
    centres = {}
    for i in ids:
        if i in products.poses:
            centres[i] = np.asarray(products.poses[i].C, dtype=float) + origin
        elif i in frames and frames[i].position is not None:
            centres[i] = np.asarray(frames[i].position, dtype=float) + origin
    if not centres:
        return None
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    for i, fp in sorted(_footprints(products).items()):
        if fp is None or getattr(fp, "is_empty", True):
            continue
        geoms = getattr(fp, "geoms", [fp])
        for g in geoms:
            x, y = g.exterior.xy
            col = STATUS_COLOURS.get(products.frame_status.get(i, "unused"), "tab:gray")
            ax.plot(np.asarray(x) + origin[0], np.asarray(y) + origin[1], color=col, lw=0.6, alpha=0.5)
    order = sorted(centres)
    xy = np.array([centres[i][:2] for i in order])
    ax.plot(xy[:, 0], xy[:, 1], "-", color="0.4", lw=0.8, zorder=2)
    for status, col in STATUS_COLOURS.items():
        sel = [k for k, i in enumerate(order) if products.frame_status.get(i, "unused") == status]
        if sel:
            no_pose = sum(1 for k in sel if order[k] not in products.poses)
            note = f", {no_pose} at GNSS" if no_pose else ""
            ax.scatter(xy[sel, 0], xy[sel, 1], s=18, color=col, label=f"{status} ({len(sel)}{note})", zorder=3)
    gn = np.array([frames[i].position[:2] + origin[:2] for i in order
                   if i in frames and frames[i].position is not None and i in products.poses])
    if len(gn):
        ax.scatter(gn[:, 0], gn[:, 1], s=12, marker="x", color="k", lw=0.7, label="GNSS", zorder=3)
    if products.dsm is not None:
        info = _raster_info(products.dsm)
        x0, y0, x1, y1 = info["bounds"]
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "--", color="tab:purple", lw=0.8,
                label="DSM extent")
    if markers:
        ref = np.array([v["reference"] for v in markers.values()])
        meas = np.array([v["status"] == "measured" for v in markers.values()])
        ctl = np.array([v["status"] == "control" for v in markers.values()])
        if len(ref):
            ax.scatter(ref[meas, 0], ref[meas, 1], marker="^", s=40, facecolor="gold", edgecolor="k",
                       label="markers (measured)", zorder=4)
            if ctl.any():
                ax.scatter(ref[ctl, 0], ref[ctl, 1], marker="s", s=40, facecolor="tab:red", edgecolor="k",
                           label="ground control", zorder=4)
            meas = meas | ctl
            if (~meas).any():
                ax.scatter(ref[~meas, 0], ref[~meas, 1], marker="^", s=40, facecolor="none", edgecolor="k",
                           label="markers (unmeasured)", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("flight track and footprints")
    ax.set_xlabel("easting (m)" if lf.crs else "x (m, local)")
    ax.set_ylabel("northing (m)" if lf.crs else "y (m, local)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(axis="x", labelrotation=30)
    ax.legend(fontsize=7, loc="best")
    return _png(fig)


def fig_residuals(e: np.ndarray) -> str | None:
    """Histogram of the reprojection residual norms."""
    from matplotlib.figure import Figure

    if e.size == 0:
        return None
    top = float(np.quantile(e, 0.995)) or float(e.max()) or 1.0
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    ax.hist(np.clip(e, 0, top), bins=40, range=(0, top), color="tab:blue", alpha=0.8)
    rmse = float(np.sqrt(np.mean(e * e)))
    ax.axvline(rmse, color="tab:red", lw=1, label=f"RMSE {rmse:.2f} px")
    ax.axvline(float(np.median(e)), color="k", lw=1, ls="--", label=f"median {np.median(e):.2f} px")
    ax.set_xlabel("reprojection residual (pixels at the matching resolution)")
    ax.set_ylabel("observations")
    ax.set_title(f"bundle-adjustment residuals ({e.size} observations)")
    ax.legend(fontsize=8)
    return _png(fig)


def fig_timings(timings: dict[str, Any]) -> str | None:
    """Horizontal bars of the seconds spent per stage."""
    from matplotlib.figure import Figure

    items = [(k, float(v["seconds"] if isinstance(v, dict) else v)) for k, v in (timings or {}).items()]
    items = [(k, s) for k, s in items if math.isfinite(s)]
    if not items:
        return None
    items.sort(key=lambda kv: kv[1])
    fig = Figure(figsize=(6, 0.35 * len(items) + 1.2))
    ax = fig.add_subplot()
    ax.barh([k for k, _ in items], [s for _, s in items], color="tab:green")
    for k, (_, s) in enumerate(items):
        ax.text(s, k, f" {s:.2f} s", va="center", fontsize=8)
    ax.set_xlabel("seconds (wall clock, summed over calls)")
    ax.set_title("time per stage")
    ax.margins(x=0.15)
    return _png(fig)


# --------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------
def build_report(
    products: Products, params: ReportParams | None = None, markers_path: str | None = None,
    log: Any = None,
) -> tuple[dict[str, Any], dict[str, str]]:
    """The report dict (``report.json``) and its figures (name -> base64 PNG)."""
    from zedmap_gis import __version__ as zedmap_version
    from zedmap_gis.metrics import dsm_quality, evaluate_markers, parse_gcp_list
    from zedmap_gis.metrics.markers import pose_set_from_document

    from .poses import poses_document

    params = params or ReportParams()
    status_counts: dict[str, int] = {}
    for i in (f.index for f in products.frames):
        s = products.frame_status.get(i, "unused")
        status_counts[s] = status_counts.get(s, 0) + 1
    e = residual_norms(products)
    quality: dict[str, Any] = {"dsm": None, "markers": None}
    if products.dsm is not None:
        try:
            quality["dsm"] = dsm_quality(products.dsm, window=params.window, area=params.area)
        except ZedmapError as exc:
            quality["dsm"] = {"status": "error", "message": str(exc)}
    quality["dsm_count"] = _count_summary(products.dsm_count)
    marker_records = None
    if markers_path:
        try:
            gcp = parse_gcp_list(markers_path)
            poses = pose_set_from_document(poses_document(products))
            quality["markers"] = evaluate_markers(gcp, poses, min_separation=params.min_separation)
            marker_records = quality["markers"]["markers"]
        except ZedmapError as exc:
            quality["markers"] = {"status": "error", "message": str(exc)}
            if log is not None:
                log("report_markers_failed", level="warning", message=f"report: markers not evaluated: {exc}")
    else:
        quality["markers"] = {"status": "not configured", "message": "set input.markers to a GCP list"}
    run_info = {k: v for k, v in products.report.items() if k != "timings"}
    report: dict[str, Any] = {
        "format": "zedmap-report",
        "version": 1,
        "zedmap_version": zedmap_version,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "preview": bool(products.preview),
        "project": products.frame.to_dict(),
        "frames": {
            "total": len(products.frames),
            "posed": len(products.poses),
            "status": status_counts,
            "list": [{"index": f.index, "name": f.name, "status": products.frame_status.get(f.index, "unused")}
                     for f in products.frames],
        },
        "clusters": len(products.clusters),
        "timings": products.report.get("timings", {}),
        "bundle_adjustment": {**bundle_summary(products),
                              "final": products.report.get("final_adjustment", {"status": "off"})},
        "residuals": residual_summary(e),
        "quality": quality,
        "products": {
            "dsm": _raster_info(products.dsm),
            "ortho": _raster_info(products.ortho),
            "cloud_points": len(products.cloud) if products.cloud is not None else None,
            "cloud_info": getattr(products.cloud, "info", None) if products.cloud is not None else None,
        },
        "run": run_info,
    }
    figures: dict[str, str] = {}
    if params.figures:
        makers = [
            ("dsm_hillshade", lambda: fig_hillshade(products.dsm, params.figure_px) if products.dsm is not None
             else None),
            ("ortho_preview", lambda: fig_ortho(products.ortho, params.figure_px) if products.ortho is not None
             else None),
            ("flight_track", lambda: fig_track(products, marker_records)),
            ("residual_histogram", lambda: fig_residuals(e)),
            ("stage_timings", lambda: fig_timings(report["timings"])),
        ]
        for name, make in makers:
            try:
                png = make()
            except Exception as exc:  # a picture must never cost the run its report
                logger.debug("report figure %s failed", name, exc_info=True)
                if log is not None:
                    log("report_figure_failed", level="warning",
                        message=f"report: figure {name} failed ({type(exc).__name__}: {exc})")
                png = None
            if png:
                figures[name] = png
    report["figures"] = sorted(figures)
    return _json_safe(report), figures


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "n/a"
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.1f}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v) if len(v) <= 8 else f"{len(v)} values"
    if isinstance(v, dict):
        return "; ".join(f"{k}: {_fmt(x)}" for k, x in list(v.items())[:12])
    return str(v)


def _table(rows: list[tuple[str, Any]], head: tuple[str, str] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append(f"<tr><th>{html.escape(head[0])}</th><th>{html.escape(head[1])}</th></tr>")
    for k, v in rows:
        out.append(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_fmt(v))}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _grid_table(header: list[str], rows: list[list[Any]]) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


CAPTIONS = {
    "dsm_hillshade": "DSM hillshade (sun from the north-west), coloured by height; nodata transparent.",
    "ortho_preview": "True ortho preview.",
    "flight_track": "Camera centres along the flight (final poses; crosses: GNSS), ground footprints "
                    "coloured by frame status, the DSM extent and the markers.",
    "residual_histogram": "Reprojection residuals of the bundle-adjustment windows.",
    "stage_timings": "Wall-clock time per stage.",
}


def render_html(report: dict[str, Any], figures: dict[str, str]) -> str:
    """A self-contained HTML page of the report (figures embedded as base64 PNGs)."""
    p = report["project"]
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        "<title>zedmap report</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;"
        "text-align:left;font-size:0.9em}th{background:#eee}figure{margin:1em 0}img{max-width:100%}"
        "figcaption{font-size:0.85em;color:#555}.warn{color:#a40}</style></head><body>",
        "<h1>zedmap report</h1>",
        f"<p>zedmap {html.escape(str(report['zedmap_version']))}, created {html.escape(report['created'])}"
        + (" &mdash; <b>preview</b> (the run is still going)" if report.get("preview") else "") + "</p>",
        "<h2>Project</h2>",
        _table([("CRS", p.get("crs") or "none (local frame)"), ("origin (m)", p.get("origin")),
                ("georeferenced", p.get("georeferenced")), ("metric scale", p.get("metric")),
                ("frames", report["frames"]["total"]), ("frames with a final pose", report["frames"]["posed"]),
                ("frame status", report["frames"]["status"]), ("clusters", report["clusters"])]),
    ]
    gc = (report.get("run", {}).get("georef") or {}).get("control")
    if gc:
        parts.append("<h2>Ground control</h2>")
        parts.append(_table([
            ("GCP list", gc.get("gcp")), ("control points used / offered", f"{gc.get('used')} / {gc.get('points')}"),
            ("check points (kept out of the fit)", gc.get("check_points") or "none"),
            ("control residual RMSE xy / z (m)", [gc.get("rmse_xy_m"), gc.get("rmse_z_m")]),
            ("GNSS offset from the control, east / north / up (m)", gc.get("gnss_offset_m") or "not estimated"),
        ] + ([("error", gc["error"])] if gc.get("error") else [])))
        if gc.get("markers"):
            parts.append(_grid_table(
                ["marker", "status", "views", "dx (m)", "dy (m)", "dz (m)", "reproj. (px)", "note"],
                [[k, v.get("status"), v.get("n_views"), v.get("dx"), v.get("dy"), v.get("dz"),
                  v.get("reprojection_px"), v.get("reason", "")] for k, v in gc["markers"].items()]))
    q = report["quality"]
    parts.append("<h2>Quality</h2>")
    d = q.get("dsm")
    if d and "coverage" in d:
        parts.append("<h3>DSM (paper Eq. 5 to 7)</h3>")
        parts.append(_table([
            ("coverage (%)", None if d["coverage"] is None else 100 * d["coverage"]),
            ("coverage denominator", f"{d['area']} ({d['n_area']} cells)"),
            ("valid cells", d["n_valid"]),
            ("global standard deviation (m)", d["std"]),
            ("NMAD (m)", d["nmad"]),
            (f"mean local std, {d['window']}x{d['window']} (m)", d["mean_local_std"]),
            ("height min / median / max (m)", [d["min"], d["median"], d["max"]]),
            ("cell size (m)", d.get("cell_size")),
        ], ("metric", "value")))
    elif d:
        parts.append(f"<p class='warn'>DSM metrics: {html.escape(_fmt(d))}</p>")
    else:
        parts.append("<p>No DSM in this run.</p>")
    m = q.get("markers") or {}
    parts.append("<h3>Markers (paper Eq. 4)</h3>")
    if "separations" in m:
        s = m["separations"]
        parts.append(_table([
            ("GCP list", m.get("gcp_list")),
            ("markers measured / listed", f"{m['n_measured']} / {m['n_markers']}"),
            ("unmeasured", m["unmeasured"] or "none"),
            ("ground control points (left out of Eq. 4)", m.get("control") or "none"),
            ("pairs", s["n_pairs"]),
            ("mean horizontal separation error (m)", s["mean_err_xy"]),
            ("mean relative horizontal error (%)", s["mean_rel_xy"]),
            ("mean vertical separation error (m)", s["mean_err_z"]),
            ("mean relative vertical error (%)", s["mean_rel_z"]),
            ("pairs left out of relative errors", f"{s['skipped_rel_xy']} horizontal, {s['skipped_rel_z']} "
             f"vertical (reference separation below {s['min_separation']:g} m)"),
            ("absolute RMSE xy / z (m, includes the georeferencing offset)",
             [m["absolute"].get("rmse_xy"), m["absolute"].get("rmse_z")]),
        ], ("metric", "value")))
        rows = [[k, v["status"], v["n_views"], *(v.get("error") or [None] * 3), v.get("reprojection_px")]
                for k, v in m["markers"].items()]
        parts.append(_grid_table(["marker", "status", "views", "dx (m)", "dy (m)", "dz (m)", "reproj. (px)"],
                                 rows))
        for w in m.get("warnings", []):
            parts.append(f"<p class='warn'>{html.escape(w)}</p>")
    else:
        parts.append(f"<p>{html.escape(m.get('status', 'not evaluated'))}: {html.escape(m.get('message', ''))}</p>")
    ba = report["bundle_adjustment"]
    parts.append("<h2>Bundle adjustment</h2>")
    parts.append(_table(list(ba["summary"].items())))
    if ba["windows"]:
        parts.append(_grid_table(
            ["cluster", "frames", "fixed", "fallback", "converged", "iterations", "RMSE initial (px)",
             "RMSE final (px)", "points", "observations", "seconds", "status"],
            [[w["cluster"], w["frames"], w["fixed"], w["fallback"], w["converged"], w["iterations"],
              w["rmse_initial"], w["rmse_final"], w["n_points"], w["n_observations"], w["seconds"],
              w["status"] + (f" ({w['message']})" if w.get("message") else "")] for w in ba["windows"]]))
    r = report["residuals"]
    if r.get("n"):
        parts.append(_table([("observations", r["n"]), ("RMSE (px)", r["rmse"]), ("median (px)", r["median"]),
                             ("95th percentile (px)", r["p95"]), ("units", r["units"])]))
    parts.append("<h2>Timings</h2>")
    parts.append(_grid_table(["stage", "seconds", "calls"],
                             [[k, v.get("seconds") if isinstance(v, dict) else v,
                               v.get("calls") if isinstance(v, dict) else None]
                              for k, v in (report.get("timings") or {}).items()]))
    if report.get("run"):
        parts.append("<h2>Run</h2>")
        parts.append(_table(list(report["run"].items())))
    pr = report["products"]
    parts.append("<h2>Products</h2>")
    parts.append(_table([("DSM", pr["dsm"]), ("ortho", pr["ortho"]), ("cloud points", pr["cloud_points"]),
                         ("cloud", pr.get("cloud_info"))]))
    if figures:
        parts.append("<h2>Pictures</h2>")
        for name in ("dsm_hillshade", "ortho_preview", "flight_track", "residual_histogram", "stage_timings"):
            if name in figures:
                parts.append(f'<figure id="{name}"><img alt="{name}" src="data:image/png;base64,{figures[name]}">'
                             f"<figcaption>{html.escape(CAPTIONS.get(name, name))}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


class ReportWriter:
    """Writes ``report.json`` and ``report.html`` (atomically)."""

    def __init__(self, params: ReportParams, context: Any = None) -> None:
        self.params = params if isinstance(params, ReportParams) else ReportParams()
        self.context = context

    def _markers_path(self) -> str | None:
        cfg = getattr(self.context, "config", None) or {}
        return (cfg.get("input") or {}).get("markers") or None

    def write(self, products: Products, out_dir: Path) -> list[Path]:
        log = getattr(self.context, "log", None)
        report, figures = build_report(products, self.params, self._markers_path(), log)
        out_dir = Path(out_dir)
        return [
            write_json_atomic(out_dir / "report.json", report),
            write_text_atomic(out_dir / "report.html", render_html(report, figures)),
        ]


@hookimpl
def zedmap_gis_writers() -> list[Implementation]:
    return [
        Implementation(
            name="report",
            stage="writer",
            factory=ReportWriter,
            params=ReportParams,
            summary="report.json + report.html: timings, BA statistics, quality metrics (Eq. 4-7), pictures.",
            requires=("matplotlib",),
        )
    ]
