"""The report's self-contained HTML page: tables of ``report.json`` and the figures as base64 PNGs."""

from __future__ import annotations

import html
import math
from typing import Any

from .figures import FIGURES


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


STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;"
    "text-align:left;font-size:0.9em}th{background:#eee}figure{margin:1em 0}img{max-width:100%}"
    "figcaption{font-size:0.85em;color:#555}.warn{color:#a40}"
)

CAPTIONS = {
    "dsm_hillshade": "DSM hillshade (sun from the north-west), coloured by height; nodata transparent.",
    "ortho_preview": "True ortho preview.",
    "flight_track": "Camera centres along the flight (final poses; crosses: GNSS), ground footprints "
                    "coloured by frame status, the DSM extent and the markers.",
    "residual_histogram": "Reprojection residuals of the bundle-adjustment windows.",
    "stage_timings": "Wall-clock time per stage.",
}


def _project(report: dict[str, Any]) -> list[str]:
    p, fr = report["project"], report["frames"]
    return ["<h2>Project</h2>", _table([
        ("CRS", p.get("crs") or "none (local frame)"), ("origin (m)", p.get("origin")),
        ("georeferenced", p.get("georeferenced")), ("metric scale", p.get("metric")),
        ("frames", fr["total"]), ("frames with a final pose", fr["posed"]),
        ("frame status", fr["status"]), ("clusters", report["clusters"])])]


def _ground_control(gc: dict[str, Any]) -> list[str]:
    parts = ["<h2>Ground control</h2>", _table([
        ("GCP list", gc.get("gcp")), ("control points used / offered", f"{gc.get('used')} / {gc.get('points')}"),
        ("check points (kept out of the fit)", gc.get("check_points") or "none"),
        ("control residual RMSE xy / z (m)", [gc.get("rmse_xy_m"), gc.get("rmse_z_m")]),
        ("GNSS offset from the control, east / north / up (m)", gc.get("gnss_offset_m") or "not estimated"),
    ] + ([("error", gc["error"])] if gc.get("error") else []))]
    if gc.get("markers"):
        parts.append(_grid_table(
            ["marker", "status", "views", "dx (m)", "dy (m)", "dz (m)", "reproj. (px)", "note"],
            [[k, v.get("status"), v.get("n_views"), v.get("dx"), v.get("dy"), v.get("dz"),
              v.get("reprojection_px"), v.get("reason", "")] for k, v in gc["markers"].items()]))
    return parts


def _dsm_quality(d: dict[str, Any] | None) -> list[str]:
    if d and "coverage" in d:
        return ["<h3>DSM (paper Eq. 5 to 7)</h3>", _table([
            ("coverage (%)", None if d["coverage"] is None else 100 * d["coverage"]),
            ("coverage denominator", f"{d['area']} ({d['n_area']} cells)"),
            ("valid cells", d["n_valid"]),
            ("global standard deviation (m)", d["std"]),
            ("NMAD (m)", d["nmad"]),
            (f"mean local std, {d['window']}x{d['window']} (m)", d["mean_local_std"]),
            ("height min / median / max (m)", [d["min"], d["median"], d["max"]]),
            ("cell size (m)", d.get("cell_size")),
        ], ("metric", "value"))]
    if d:
        return [f"<p class='warn'>DSM metrics: {html.escape(_fmt(d))}</p>"]
    return ["<p>No DSM in this run.</p>"]


def _coverage(c: dict[str, Any] | None) -> list[str]:
    if not c:
        return []
    if "fraction" not in c or "area_m2" not in c:
        return [f"<p class='warn'>Coverage of the ground two or more frames see: {html.escape(_fmt(c))}</p>"]
    return ["<h3>The ground two or more frames see</h3>", _table([
        ("DSM coverage of it (%)", None if c["fraction"] is None else 100 * c["fraction"]),
        ("ground two or more frames see (m²)", c["area_m2"]),
        ("of it covered by valid DSM cells (m²)", c["covered_m2"]),
        ("ground any frame sees (m²)", c.get("seen_m2")),
        ("ground height of the footprints (m)", c.get("ground_z")),
        ("frames / without a footprint", [c.get("frames"), c.get("frames_without_footprint")]),
    ], ("metric", "value"))]


def _markers(m: dict[str, Any]) -> list[str]:
    parts = ["<h3>Markers (paper Eq. 4)</h3>"]
    if "separations" not in m:
        parts.append(f"<p>{html.escape(m.get('status', 'not evaluated'))}: {html.escape(m.get('message', ''))}</p>")
        return parts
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
    parts.append(_grid_table(["marker", "status", "views", "dx (m)", "dy (m)", "dz (m)", "reproj. (px)"], rows))
    parts.extend(f"<p class='warn'>{html.escape(w)}</p>" for w in m.get("warnings", []))
    return parts


def _bundle(ba: dict[str, Any], r: dict[str, Any]) -> list[str]:
    parts = ["<h2>Bundle adjustment</h2>", _table(list(ba["summary"].items()))]
    if ba["windows"]:
        parts.append(_grid_table(
            ["cluster", "frames", "fixed", "fallback", "converged", "iterations", "RMSE initial (px)",
             "RMSE final (px)", "points", "observations", "seconds", "status"],
            [[w["cluster"], w["frames"], w["fixed"], w["fallback"], w["converged"], w["iterations"],
              w["rmse_initial"], w["rmse_final"], w["n_points"], w["n_observations"], w["seconds"],
              w["status"] + (f" ({w['message']})" if w.get("message") else "")] for w in ba["windows"]]))
    if r.get("n"):
        parts.append(_table([("observations", r["n"]), ("RMSE (px)", r["rmse"]), ("median (px)", r["median"]),
                             ("95th percentile (px)", r["p95"]), ("units", r["units"])]))
    return parts


def _timings(timings: dict[str, Any]) -> list[str]:
    return ["<h2>Timings</h2>", _grid_table(
        ["stage", "seconds", "calls"],
        [[k, v.get("seconds") if isinstance(v, dict) else v, v.get("calls") if isinstance(v, dict) else None]
         for k, v in timings.items()])]


def _pictures(figures: dict[str, str]) -> list[str]:
    if not figures:
        return []
    parts = ["<h2>Pictures</h2>"]
    for name in FIGURES:
        if name in figures:
            parts.append(f'<figure id="{name}"><img alt="{name}" src="data:image/png;base64,{figures[name]}">'
                         f"<figcaption>{html.escape(CAPTIONS.get(name, name))}</figcaption></figure>")
    return parts


def render_html(report: dict[str, Any], figures: dict[str, str]) -> str:
    """A self-contained HTML page of the report (figures embedded as base64 PNGs)."""
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        "<title>zedmap report</title>",
        f"<style>{STYLE}</style></head><body>",
        "<h1>zedmap report</h1>",
        f"<p>zedmap {html.escape(str(report['zedmap_version']))}, created {html.escape(report['created'])}"
        + (" &mdash; <b>preview</b> (the run is still going)" if report.get("preview") else "") + "</p>",
        *_project(report),
    ]
    gc = (report.get("run", {}).get("georef") or {}).get("control")
    if gc:
        parts += _ground_control(gc)
    q = report["quality"]
    parts.append("<h2>Quality</h2>")
    parts += _dsm_quality(q.get("dsm"))
    parts += _coverage(report.get("coverage"))
    parts += _markers(q.get("markers") or {})
    parts += _bundle(report["bundle_adjustment"], report["residuals"])
    parts += _timings(report.get("timings") or {})
    if report.get("run"):
        parts += ["<h2>Run</h2>", _table(list(report["run"].items()))]
    pr = report["products"]
    parts += ["<h2>Products</h2>", _table([("DSM", pr["dsm"]), ("ortho", pr["ortho"]),
                                          ("cloud points", pr["cloud_points"]), ("cloud", pr.get("cloud_info"))])]
    parts += _pictures(figures)
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
