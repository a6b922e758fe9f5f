"""Small self-contained HTML reports from ``zedmap evaluate --json`` (standard library only)."""

from __future__ import annotations

import html
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.3em; } h2 { font-size: 1.1em; margin-top: 1.5em; }
table { border-collapse: collapse; margin: 0.5em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #eee; } p.note { color: #555; font-size: 0.9em; }
"""


def fmt(value: Any, digits: int = 3, unit: str = "") -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value}{unit}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        return f"{value:.{digits}f}{unit}"
    return str(value)


def _row(cells: Iterable[Any], header: bool = False) -> str:
    tag = "th" if header else "td"
    out = []
    for c in cells:
        numeric = not header and isinstance(c, (int, float)) and not isinstance(c, bool)
        text = fmt(c) if numeric or c is None else str(c)
        cls = ' class="n"' if numeric else ""
        out.append(f"<{tag}{cls}>{html.escape(text)}</{tag}>")
    return "<tr>" + "".join(out) + "</tr>"


def table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    body = "\n".join(_row(r) for r in rows)
    return f"<table>\n{_row(header, header=True)}\n{body}\n</table>"


def document(title: str, sections: Iterable[str]) -> str:
    return (
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
        f"<title>{html.escape(title)}</title><style>{STYLE}</style></head>\n<body>\n"
        f"<h1>{html.escape(title)}</h1>\n" + "\n".join(sections) + "\n</body></html>\n"
    )


def _pct(v: Any) -> Any:
    return 100.0 * v if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def quality_section(res: Mapping[str, Any]) -> str:
    q = res.get("quality") or {}
    rows = [
        ("Coverage (Eq. 5)", fmt(_pct(q.get("coverage")), 2, " %"),
         f"{q.get('n_valid')} valid of {q.get('n_area')} cells in the area ({q.get('area')})"),
        ("Standard deviation of heights (Eq. 6)", fmt(q.get("std"), 3, " m"), ""),
        ("NMAD of heights (Eq. 6)", fmt(q.get("nmad"), 3, " m"), "1.4826 median |h - median h|"),
        (f"Mean local std, {q.get('window')}x{q.get('window')} (Eq. 7)", fmt(q.get("mean_local_std"), 3, " m"),
         f"{q.get('n_local')} cells"),
        ("Height range", f"{fmt(q.get('min'), 2)} .. {fmt(q.get('max'), 2)} m",
         f"median {fmt(q.get('median'), 2)} m, mean {fmt(q.get('mean'), 2)} m"),
        ("Cell size", fmt(q.get("cell_size"), 3, " m"), f"{q.get('n_cells')} cells in the raster"),
    ]
    return (f"<h2>DSM quality</h2>\n<p>{html.escape(str(res.get('dsm')))} "
            f"({html.escape(str(res.get('crs') or 'no CRS'))})</p>\n"
            + table(("metric", "value", "notes"), rows))


def reference_section(ref: Mapping[str, Any]) -> str:
    o = ref.get("offset") or {}
    rows = []
    for key, title in (("raw", "before alignment"), ("aligned", "after alignment")):
        s = ref.get(key) or {}
        rows.append((title, fmt(s.get("rmse"), 3, " m"), fmt(s.get("nmad"), 3, " m"),
                     fmt(s.get("median"), 3, " m"), fmt(s.get("abs_p95"), 3, " m"), s.get("n")))
    return (
        f"<h2>Against the reference DSM</h2>\n<p>{html.escape(str(ref.get('path')))}: alignment "
        f"{html.escape(str(ref.get('align')))}, offset (estimate - reference) dx {fmt(o.get('dx'))} m, "
        f"dy {fmt(o.get('dy'))} m, dz {fmt(o.get('dz'))} m; completeness "
        f"{fmt(_pct(ref.get('completeness')), 2, ' %')} ({ref.get('n_both_in_area')} of "
        f"{ref.get('n_reference_in_area')} reference cells).</p>\n"
        + table(("", "RMSE", "NMAD", "median", "|d| 95 %", "cells"), rows)
    )


def markers_section(m: Mapping[str, Any]) -> str:
    s = m.get("separations") or {}
    a = m.get("absolute") or {}
    summary = table(
        ("metric", "horizontal", "vertical"),
        [
            ("mean error of pair separations (Eq. 4)", fmt(s.get("mean_err_xy"), 3, " m"),
             fmt(s.get("mean_err_z"), 3, " m")),
            ("mean relative error", fmt(s.get("mean_rel_xy"), 3, " %"), fmt(s.get("mean_rel_z"), 3, " %")),
            ("pairs in the relative error", s.get("n_rel_xy"), s.get("n_rel_z")),
            ("absolute RMSE (includes the georeferencing offset)", fmt(a.get("rmse_xy"), 3, " m"),
             fmt(a.get("rmse_z"), 3, " m")),
        ],
    )
    pairs = table(
        ("marker A", "marker B", "ref. xy (m)", "est. xy (m)", "error xy (m)", "rel. xy (%)",
         "ref. z (m)", "est. z (m)", "error z (m)", "rel. z (%)"),
        [(p.get("a"), p.get("b"), p.get("ref_xy"), p.get("est_xy"), p.get("err_xy"), p.get("rel_xy"),
          p.get("ref_z"), p.get("est_z"), p.get("err_z"), p.get("rel_z")) for p in s.get("pairs") or []],
    )
    per_marker = table(
        ("marker", "status", "views", "error x (m)", "error y (m)", "error z (m)", "reprojection (px)"),
        [(name, d.get("status"), d.get("n_views"), *((d.get("error") or [None] * 3)[:3]),
          d.get("reprojection_px")) for name, d in sorted((m.get("markers") or {}).items())],
    )
    unmeasured = ", ".join(m.get("unmeasured") or []) or "none"
    control = ", ".join(m.get("control") or [])
    control_note = (f"<p class=\"note\">left out as the run's ground control points: {html.escape(control)}</p>"
                    if control else "")
    warnings = "".join(f"<p class=\"note\">warning: {html.escape(str(w))}</p>" for w in m.get("warnings") or [])
    note = f"<p class=\"note\">{html.escape(str(s.get('note')))}</p>" if s.get("note") else ""
    return (
        f"<h2>Marker distances</h2>\n<p>{html.escape(str(m.get('gcp_list')))}: {m.get('n_measured')} of "
        f"{m.get('n_markers')} markers measured (unmeasured: {html.escape(unmeasured)}), "
        f"{s.get('n_pairs')} pairs.</p>\n{summary}\n{note}{control_note}{warnings}\n<h2>Pairs</h2>\n{pairs}\n"
        f"<h2>Markers</h2>\n{per_marker}"
    )


def evaluation_report(res: Mapping[str, Any], title: str = "ZeD-MAP evaluation") -> str:
    """The whole ``zedmap evaluate --json`` result as one HTML page."""
    sections = []
    if res.get("quality"):
        sections.append(quality_section(res))
    if res.get("reference"):
        sections.append(reference_section(res["reference"]))
    if res.get("markers"):
        sections.append(markers_section(res["markers"]))
    return document(title, sections)


def markers_report(res: Mapping[str, Any]) -> str:
    """Only the marker part (the "Marker distance errors" algorithm)."""
    m = res.get("markers")
    if not m:
        return document("ZeD-MAP marker distance errors", ["<p>No marker result.</p>"])
    return document("ZeD-MAP marker distance errors", [markers_section(m)])
