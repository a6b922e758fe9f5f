"""``report``: ``report.json`` and a self-contained ``report.html`` for a run.

Contents (both files): per-stage timings (``products.report["timings"]``),
bundle-adjustment statistics per window and over the run, the reprojection
residuals, the quality metrics of :mod:`zedmap_gis.metrics` computed from the
products (paper Eq. 5 to 7 on the DSM always; marker separation errors,
Eq. 4, when ``input.markers`` names a GCP list), the fraction of the ground
two or more frames see that the DSM covers (``coverage``,
:mod:`zedmap_gis.metrics.coverage`), the run's other report entries
(georeferencing, fusion...), and, in the HTML, pictures made with
matplotlib's Agg backend and embedded as base64 PNGs: DSM hillshade, ortho
preview, flight track with footprints, residual histogram and stage timings.

:mod:`.numbers` computes ``report.json``, :mod:`.figures` draws the pictures,
:mod:`.html` lays out the page; this module is the writer plugin.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.io import write_json_atomic, write_text_atomic
from zedmap_gis.model import Products
from zedmap_gis.stages import Implementation, WriterParams

from ..poses import markers_list
from .figures import make_figures
from .html import render_html
from .numbers import json_safe, quality, report_numbers, residual_norms

__all__ = ["ReportParams", "ReportWriter", "build_report", "render_html"]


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


def build_report(
    products: Products, params: ReportParams | None = None, markers_path: str | None = None,
    log: Callable[..., Any] | None = None,
) -> tuple[dict[str, Any], dict[str, str]]:
    """The report dict (``report.json``) and its figures (name -> base64 PNG)."""
    params = params or ReportParams()
    e = residual_norms(products)
    q = quality(products, params.window, params.area, markers_path, params.min_separation, log)
    report = report_numbers(products, e, q)
    figures: dict[str, str] = {}
    if params.figures:
        figures = make_figures(products, e, (q["markers"] or {}).get("markers"), report["timings"],
                               params.figure_px, log)
    report["figures"] = sorted(figures)
    return json_safe(report), figures


class ReportWriter:
    """Writes ``report.json`` and ``report.html`` (atomically)."""

    def __init__(self, params: ReportParams, context: Any = None) -> None:
        self.params = params if isinstance(params, ReportParams) else ReportParams()
        self.context = context

    def write(self, products: Products, out_dir: Path) -> list[Path]:
        report, figures = build_report(products, self.params, markers_list(self.context),
                                       getattr(self.context, "log", None))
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
