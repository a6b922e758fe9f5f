"""The report's pictures: matplotlib figures (Agg canvas, no pyplot state) as base64 PNGs."""

from __future__ import annotations

import base64
import io
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from zedmap_gis.model import Products, Raster

from .numbers import RESIDUAL_BINS, RESIDUAL_UNITS, cell_size, histogram_top, raster_info

logger = logging.getLogger("zedmap_gis")

# Figure names in the order the HTML page shows them.
FIGURES = ("dsm_hillshade", "ortho_preview", "flight_track", "residual_histogram", "stage_timings")

STATUS_COLOURS = {"anchor": "tab:blue", "window": "tab:green", "localized": "tab:purple",
                  "fallback": "tab:red", "member": "tab:orange", "unused": "tab:gray"}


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


def _map_axes(ax: Any, title: str) -> None:
    ax.set_title(title)
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(axis="x", labelrotation=30)


def fig_hillshade(dsm: Raster, max_px: int) -> str:
    """DSM hillshade blended with a height colour ramp, nodata transparent; at most ``max_px`` pixels a side."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LightSource, Normalize
    from matplotlib.figure import Figure

    from zedmap_gis.metrics import heights_of

    z, valid = heights_of(dsm)
    rows, cols = z.shape
    s = _stride(rows, cols, max_px)
    zs, vs = z[::s, ::s], valid[::s, ::s]
    cell = cell_size(dsm.transform) * s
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
    sm = ScalarMappable(norm=Normalize(lo, hi), cmap=colormaps["terrain"])
    fig.colorbar(sm, ax=ax, label="height (m)", shrink=0.8)
    _map_axes(ax, "DSM hillshade")
    return _png(fig)


def fig_ortho(ortho: Raster, max_px: int) -> str:
    """RGB(A) preview of the true ortho; at most ``max_px`` pixels a side."""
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
    _map_axes(ax, "true ortho")
    return _png(fig)


def _footprints(products: Products) -> dict[int, Any]:
    fps = dict(getattr(products, "footprints", {}) or {})
    for c in products.clusters:
        for i, fp in c.footprints.items():
            fps.setdefault(i, fp)
    return fps


def _camera_centres(products: Products) -> dict[int, np.ndarray]:
    """CRS centre (metres) of every frame: its final pose, else its GNSS position."""
    origin = np.asarray(products.frame.origin, dtype=float)
    frames = {f.index: f for f in products.frames}
    centres = {}
    for i in sorted(set(frames) | set(products.poses)):
        if i in products.poses:
            centres[i] = np.asarray(products.poses[i].C, dtype=float) + origin
        elif i in frames and frames[i].position is not None:
            centres[i] = np.asarray(frames[i].position, dtype=float) + origin
    return centres


def _plot_markers(ax: Any, markers: dict[str, Any]) -> None:
    ref = np.array([v["reference"] for v in markers.values()])
    meas = np.array([v["status"] == "measured" for v in markers.values()])
    ctl = np.array([v["status"] == "control" for v in markers.values()])
    if not len(ref):
        return
    ax.scatter(ref[meas, 0], ref[meas, 1], marker="^", s=40, facecolor="gold", edgecolor="k",
               label="markers (measured)", zorder=4)
    if ctl.any():
        ax.scatter(ref[ctl, 0], ref[ctl, 1], marker="s", s=40, facecolor="tab:red", edgecolor="k",
                   label="ground control", zorder=4)
    meas = meas | ctl
    if (~meas).any():
        ax.scatter(ref[~meas, 0], ref[~meas, 1], marker="^", s=40, facecolor="none", edgecolor="k",
                   label="markers (unmeasured)", zorder=4)


def fig_track(products: Products, markers: dict[str, Any] | None) -> str | None:
    """Camera centres along the flight, their footprints, the DSM extent and markers (CRS metres)."""
    from matplotlib.figure import Figure

    lf = products.frame
    origin = np.asarray(lf.origin, dtype=float)
    frames = {f.index: f for f in products.frames}
    centres = _camera_centres(products)
    if not centres:
        return None
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    for i, fp in sorted(_footprints(products).items()):
        if fp is None or getattr(fp, "is_empty", True):
            continue
        for g in getattr(fp, "geoms", [fp]):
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
        x0, y0, x1, y1 = raster_info(products.dsm)["bounds"]
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "--", color="tab:purple", lw=0.8,
                label="DSM extent")
    if markers:
        _plot_markers(ax, markers)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("flight track and footprints")
    ax.set_xlabel("easting (m)" if lf.crs else "x (m, local)")
    ax.set_ylabel("northing (m)" if lf.crs else "y (m, local)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(axis="x", labelrotation=30)
    ax.legend(fontsize=7, loc="best")
    return _png(fig)


def fig_residuals(e: np.ndarray) -> str | None:
    """Histogram of the reprojection residual norms (pixels), with their RMSE and median."""
    from matplotlib.figure import Figure

    if e.size == 0:
        return None
    top = histogram_top(e)
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    ax.hist(np.clip(e, 0, top), bins=RESIDUAL_BINS, range=(0, top), color="tab:blue", alpha=0.8)
    rmse = float(np.sqrt(np.mean(e * e)))
    ax.axvline(rmse, color="tab:red", lw=1, label=f"RMSE {rmse:.2f} px")
    ax.axvline(float(np.median(e)), color="k", lw=1, ls="--", label=f"median {np.median(e):.2f} px")
    ax.set_xlabel(f"reprojection residual ({RESIDUAL_UNITS})")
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


def make_figures(
    products: Products, residuals: np.ndarray, markers: dict[str, Any] | None, timings: dict[str, Any],
    max_px: int, log: Callable[..., Any] | None = None,
) -> dict[str, str]:
    """Every figure the run has data for (name -> base64 PNG); a failing figure is logged and left out."""
    makers: dict[str, Callable[[], str | None]] = {
        "dsm_hillshade": lambda: fig_hillshade(products.dsm, max_px) if products.dsm is not None else None,
        "ortho_preview": lambda: fig_ortho(products.ortho, max_px) if products.ortho is not None else None,
        "flight_track": lambda: fig_track(products, markers),
        "residual_histogram": lambda: fig_residuals(residuals),
        "stage_timings": lambda: fig_timings(timings),
    }
    figures: dict[str, str] = {}
    for name in FIGURES:
        try:
            png = makers[name]()
        except Exception as exc:  # a picture must never cost the run its report
            logger.debug("report figure %s failed", name, exc_info=True)
            if log is not None:
                log("report_figure_failed", level="warning",
                    message=f"report: figure {name} failed ({type(exc).__name__}: {exc})")
            png = None
        if png:
            figures[name] = png
    return figures
