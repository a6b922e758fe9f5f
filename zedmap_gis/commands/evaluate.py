"""``zedmap evaluate``: quality metrics of a DSM, against references and markers (paper Eq. 4 to 7)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from ..errors import ZedmapError
from ..progress import Progress

EPILOG = """\
metrics (metres unless stated):
  coverage            valid DSM cells / cells of the surveyed area (--area)
  std, nmad           standard deviation and 1.4826 * median(|h - median h|) of the heights
  mean local std      mean over valid cells of the std in the K x K window (--window)
  reference DSM       estimate - reference on the reference grid: offset removed by --align,
                      raw and aligned RMSE / NMAD, completeness inside the estimate's area
  markers (Eq. 4)     markers triangulated with the run's final poses (RUN/poses.json);
                      errors of horizontal / vertical separations of every marker pair
  cloud-to-cloud      nearest-neighbour distances estimate -> reference where the reference
                      has data: median, NMAD, and the vertical offset (median z difference
                      of horizontal neighbours); --align also applies here

examples:
  zedmap evaluate out/dsm.tif
  zedmap evaluate out/dsm.tif --reference sim/truth/dsm.tif --align xyz
  zedmap evaluate out/dsm.tif --markers sim/gcp_list.txt --run out --json
  zedmap evaluate out/dsm.tif --reference-cloud ref.laz --cloud out/points.laz -o quality.json
"""


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "evaluate",
        parents=[common],
        help="quality metrics of a DSM (coverage, NMAD, local std) and against references",
        description=(
            "Quality of a reconstruction: paper Eq. 5 to 7 on a DSM, height differences against a "
            "reference DSM, marker separation errors (Eq. 4) from a GCP list and a run's final "
            "poses, and cloud-to-cloud distances against a reference point cloud."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dsm", metavar="DSM", help="the DSM to evaluate (GeoTIFF, heights in metres)")
    g = p.add_argument_group("DSM metrics")
    g.add_argument("--window", type=int, default=3, metavar="K",
                   help="local standard deviation window, odd number of cells (default 3)")
    g.add_argument("--area", default="hull", metavar="hull|extent|footprints|FILE",
                   help="surveyed area for coverage and completeness: convex hull of the valid cells "
                        "(default), the whole raster extent, the union of the fused depth maps' ground "
                        "footprints (the run's cameras.geojson, from --run or the DSM's folder), or a "
                        "GeoJSON polygon file (WGS84, or with a 'crs' member)")
    g = p.add_argument_group("reference DSM")
    g.add_argument("--reference", metavar="REF_DSM", help="reference DSM (e.g. the simulator's truth/dsm.tif)")
    g.add_argument("--align", choices=("none", "vertical", "xyz", "rigid", "similarity"), default="vertical",
                   help="remove nothing, the median vertical offset (default), a 3D shift (also used for "
                        "the cloud-to-cloud comparison), a shift + rotation (rigid), or + scale (similarity): "
                        "the last two compare shapes without the GNSS georeferencing error")
    g.add_argument("--resampling", choices=("bilinear", "nearest"), default="bilinear",
                   help="how the estimate is sampled on the reference grid (default bilinear)")
    g.add_argument("--max-shift", type=float, default=10.0, metavar="M",
                   help="largest horizontal shift searched by --align xyz (metres, default 10)")
    g.add_argument("--difference", metavar="TIF",
                   help="write the aligned height difference (estimate - reference, m) as a COG")
    g.add_argument("--reference-surface", choices=("auto", "points", "columns"), default="auto",
                   help="what a finer reference's cells stand for when aggregated onto the DSM's cells: "
                        "surface samples at their centres (points), or flat-topped columns counted in every "
                        "cell they overlap (columns, the simulator's scene); auto (default) reads the "
                        "reference's ZEDMAP_SURFACE tag, else points")
    g = p.add_argument_group("markers (paper Eq. 4)")
    g.add_argument("--markers", metavar="GCP_LIST", help="OpenDroneMap gcp_list.txt with marker image observations")
    g.add_argument("--run", metavar="RUN_DIR", help="run folder with poses.json (or a poses JSON file)")
    g.add_argument("--min-separation", type=float, default=1.0, metavar="M",
                   help="skip pairs closer than this (metres) in the relative errors (default 1)")
    g = p.add_argument_group("point clouds")
    g.add_argument("--reference-cloud", metavar="REF_LAZ", help="reference point cloud (LAS/LAZ)")
    g.add_argument("--cloud", metavar="EST_LAZ", help="estimated point cloud (LAS/LAZ)")
    g.add_argument("--max-points", type=int, default=100_000, metavar="N",
                   help="deterministic subsample of the estimated cloud (default 100000)")
    g = p.add_argument_group("output")
    g.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    g.add_argument("-o", "--output", metavar="REPORT_JSON", help="also write the JSON to this file")
    p.set_defaults(func=run)


# --------------------------------------------------------------------------
def _read_dsm(path: str, what: str) -> Any:
    from ..io import read_raster

    p = Path(path)
    if not p.is_file():
        raise ZedmapError(f"{what} not found", p)
    try:
        raster = read_raster(p, band=1)
    except Exception as exc:
        raise ZedmapError(f"cannot read {what} as a raster ({type(exc).__name__}: {exc})", p) from None
    return raster


def _read_cloud(path: str, what: str) -> tuple[Any, str | None]:
    from ..io import read_laz

    p = Path(path)
    if not p.is_file():
        raise ZedmapError(f"{what} not found", p)
    try:
        pts, _, crs = read_laz(p)
    except Exception as exc:
        raise ZedmapError(f"cannot read {what} as LAS/LAZ ({type(exc).__name__}: {exc})", p) from None
    if len(pts) == 0:
        raise ZedmapError(f"{what} has no points", p)
    return pts, crs


def read_area(path: str | Path, target_crs: str | None, where: Any = None) -> Any:
    """A GeoJSON polygon (Feature, FeatureCollection or geometry) in ``target_crs``.

    Coordinates are WGS84 longitude/latitude (RFC 7946) unless the file has a
    legacy ``crs`` member (``{"properties": {"name": ...}}``). ``where``, if
    given, keeps only the features whose ``properties`` it accepts.
    """
    import numpy as np
    import shapely
    from shapely.geometry import shape
    from shapely.ops import unary_union

    p = Path(path)
    if not p.is_file():
        raise ZedmapError("area file not found (use hull, extent or a GeoJSON file)", p)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        if data.get("type") == "FeatureCollection":
            geoms = [shape(f["geometry"]) for f in data["features"]
                     if f.get("geometry") and (where is None or where(f.get("properties") or {}))]
        elif data.get("type") == "Feature":
            geoms = [shape(data["geometry"])]
        else:
            geoms = [shape(data)]
    except Exception as exc:
        raise ZedmapError(f"cannot read the area as GeoJSON ({type(exc).__name__}: {exc})", p) from None
    geom = unary_union([g for g in geoms if g.geom_type in ("Polygon", "MultiPolygon")])
    if geom.is_empty:
        raise ZedmapError("the area file holds no polygon", p)
    src = (data.get("crs") or {}).get("properties", {}).get("name") if isinstance(data.get("crs"), dict) else None
    src = src or "EPSG:4326"
    if target_crs is not None:
        from pyproj import CRS, Transformer

        try:
            same = CRS.from_user_input(src) == CRS.from_user_input(target_crs)
        except Exception as exc:
            raise ZedmapError(f"unknown CRS in the area file ({exc})", p) from None
        if not same:
            tr = Transformer.from_crs(src, target_crs, always_xy=True)
            geom = shapely.transform(geom, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
    return geom


FOOTPRINTS_AREA = "union of the fused depth maps' ground footprints"


def footprints_area(run_dir: Path, target_crs: str | None) -> Any:
    """The surveyed area of a run: the union of the ground footprints of the frames whose
    depth maps were fused (``cameras.geojson`` of ``run_dir``), in ``target_crs``."""
    path = run_dir / "cameras.geojson"
    if not path.is_file():
        raise ZedmapError("no cameras.geojson for --area footprints (give the run folder with --run)", path)
    return read_area(path, target_crs,
                     where=lambda props: props.get("kind") == "footprint" and bool(props.get("depth_map")))


def evaluate(args: argparse.Namespace, progress: Progress | None = None) -> dict[str, Any]:
    """Every metric the arguments ask for, as one JSON-ready dict."""
    from ..metrics import cloud_to_cloud, compare_dsm, dsm_quality, evaluate_markers, parse_gcp_list, read_poses

    if bool(args.markers) != bool(args.run):
        raise ZedmapError("--markers and --run go together (the GCP list and the run's poses)")
    if bool(args.reference_cloud) != bool(args.cloud):
        raise ZedmapError("--reference-cloud and --cloud go together")
    if args.window < 3 or args.window % 2 == 0:
        raise ZedmapError(f"--window must be an odd number of at least 3 (got {args.window})")
    dsm = _read_dsm(args.dsm, "DSM")
    area: Any = args.area
    if area == "footprints":
        area = footprints_area(Path(args.run) if args.run else Path(args.dsm).parent, dsm.crs)
    elif area not in ("hull", "extent"):
        area = read_area(area, dsm.crs)
    quality = dsm_quality(dsm, window=args.window, area=area)
    if args.area == "footprints":
        quality["area"] = FOOTPRINTS_AREA
    out: dict[str, Any] = {
        "zedmap_evaluate": 1,
        "dsm": str(Path(args.dsm)),
        "crs": dsm.crs,
        "quality": quality,
        "reference": None,
        "markers": None,
        "cloud": None,
    }
    if args.reference:
        ref = _read_dsm(args.reference, "reference DSM")
        diff: list = []
        try:
            res = compare_dsm(dsm, ref, align=args.align, resampling=args.resampling, area=area,
                              max_shift=args.max_shift, difference=diff if args.difference else None,
                              surface=args.reference_surface)
        except ZedmapError as exc:
            raise ZedmapError(str(exc), args.reference) from None
        if args.difference and diff:
            from ..io import write_cog

            write_cog(args.difference, diff[0])
            res["difference"] = str(Path(args.difference))
        out["reference"] = {"path": str(Path(args.reference)), **res}
        out["reference"]["floor"] = _floor(dsm, ref, args, area)
        if args.area == "footprints":
            out["reference"]["area"] = FOOTPRINTS_AREA
    if args.markers:
        gcp = parse_gcp_list(args.markers)
        poses = read_poses(args.run)
        out["markers"] = evaluate_markers(gcp, poses, min_separation=args.min_separation)
    if args.cloud:
        est, est_crs = _read_cloud(args.cloud, "estimated cloud")
        ref_pts, ref_crs = _read_cloud(args.reference_cloud, "reference cloud")
        if est_crs and ref_crs:
            from pyproj import CRS, Transformer

            if CRS.from_user_input(est_crs) != CRS.from_user_input(ref_crs):
                tr = Transformer.from_crs(est_crs, ref_crs, always_xy=True)
                x, y = tr.transform(est[:, 0], est[:, 1])
                est = est.copy()
                est[:, 0], est[:, 1] = x, y
        res = cloud_to_cloud(est, ref_pts, align=args.align, max_points=args.max_points)
        out["cloud"] = {"path": str(Path(args.cloud)), "reference_path": str(Path(args.reference_cloud)),
                        "crs_warning": None if (est_crs and ref_crs) else "a cloud has no CRS: compared as is",
                        **res}
    return out


def _floor(dsm: Any, ref: Any, args: argparse.Namespace, area: Any) -> dict[str, Any]:
    """The same comparison for a flawless DSM on the estimate's grid and cells
    (:func:`~zedmap_gis.metrics.perfect_dsm`): the error the comparison itself
    leaves. Zero when the reference is finer and aggregated onto the estimate's
    lattice; otherwise the cells that straddle height steps, interpolated across them."""
    from ..metrics import compare_dsm, perfect_dsm

    try:
        res = compare_dsm(perfect_dsm(ref, dsm, surface=args.reference_surface), ref, align=args.align,
                          resampling=args.resampling, area=area, max_shift=args.max_shift,
                          surface=args.reference_surface)
    except ZedmapError as exc:
        return {"status": f"not computed: {exc}"}
    return {"status": "ok", "definition": "the reference rasterised with the max rule on the estimate's grid "
            "and valid cells, compared in the same way", "aligned": res["aligned"], "raw": res["raw"]}


# --------------------------------------------------------------------------
def _f(v: Any, digits: int = 3, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, int):
        return f"{v}{unit}"
    return f"{v:.{digits}f}{unit}"


def format_table(res: dict[str, Any]) -> str:
    """The human-readable summary printed by ``zedmap evaluate``."""
    lines = [f"DSM {res['dsm']} ({res['crs'] or 'no CRS'})"]
    q = res["quality"]
    rows = [
        ("coverage", _f(100 * q["coverage"] if q["coverage"] == q["coverage"] else None, 2, " %"),
         f"{q['n_valid']} valid cells, area = {q['area']} ({q['n_area']} cells)"),
        ("global std", _f(q["std"], 3, " m"), ""),
        ("NMAD", _f(q["nmad"], 3, " m"), ""),
        (f"mean local std ({q['window']}x{q['window']})", _f(q["mean_local_std"], 3, " m"),
         f"{q['n_local']} cells"),
        ("height range", f"{_f(q['min'], 2)} .. {_f(q['max'], 2)} m", f"median {_f(q['median'], 2)} m"),
    ]
    lines += [f"  {a:<28} {b:>14}  {c}".rstrip() for a, b, c in rows]
    r = res.get("reference")
    if r:
        o = r["offset"]
        lines.append(f"reference DSM {r['path']} (align {r['align']}, {r['resampling']}, "
                     f"on the {r.get('cells', 'reference')}'s cells"
                     + (f", reference as {r['reference_surface']}" if r.get("reference_aggregated") else "") + ")")
        lines.append(f"  {'offset est - ref':<28} {'':>14}  dx {_f(o['dx'])} m, dy {_f(o['dy'])} m, "
                     f"dz {_f(o['dz'])} m")
        for key, title in (("raw", "before alignment"), ("aligned", "after alignment")):
            s = r[key]
            lines.append(f"  {'RMSE ' + title:<28} {_f(s['rmse'], 3, ' m'):>14}  "
                         f"NMAD {_f(s['nmad'])} m, median {_f(s['median'])} m, "
                         f"|d| 95 % {_f(s['abs_p95'])} m, n {s['n']}")
        bands = r.get("by_step_distance")
        if bands:
            lines.append(f"  {'RMSE step / next / farther':<28} "
                         f"{' / '.join(_f(b['rmse_m'], 2) for b in bands) + ' m':>14}  "
                         f"{' / '.join(_f(100 * b['share_of_squared_error'], 0) for b in bands)} % of the "
                         f"squared error, on {' / '.join(_f(100 * b['share_of_cells'], 1) for b in bands)} % "
                         "of the cells (height steps of the reference over 0.5 m)")
        fl = r.get("floor", {})
        if fl.get("status") == "ok":
            lines.append(f"  {'a flawless DSM on this grid':<28} {_f(fl['aligned']['rmse'], 3, ' m'):>14}  "
                         f"NMAD {_f(fl['aligned']['nmad'])} m (what the comparison itself adds)")
        lines.append(f"  {'completeness':<28} {_f(100 * r['completeness'], 2, ' %'):>14}  "
                     f"{r['n_both_in_area']} of {r['n_reference_in_area']} reference cells in the area")
        if r.get("search", {}).get("at_limit"):
            lines.append("  warning: the horizontal shift reached --max-shift")
    m = res.get("markers")
    if m:
        s = m["separations"]
        lines.append(f"markers {m['gcp_list']}: {m['n_measured']} of {m['n_markers']} measured"
                     + (f" (unmeasured: {', '.join(m['unmeasured'])})" if m["unmeasured"] else ""))
        if m.get("control"):
            lines.append(f"  left out as the run's ground control: {', '.join(m['control'])}")
        lines.append(f"  {'pairs':<28} {s['n_pairs']:>14}")
        lines.append(f"  {'mean horizontal error':<28} {_f(s['mean_err_xy'], 3, ' m'):>14}  "
                     f"relative {_f(s['mean_rel_xy'], 3, ' %')} over {s['n_rel_xy']} pairs")
        lines.append(f"  {'mean vertical error':<28} {_f(s['mean_err_z'], 3, ' m'):>14}  "
                     f"relative {_f(s['mean_rel_z'], 3, ' %')} over {s['n_rel_z']} pairs")
        if s["skipped_rel_xy"] or s["skipped_rel_z"]:
            lines.append(f"  ({s['note']}: {s['skipped_rel_xy']} horizontal, {s['skipped_rel_z']} vertical)")
        a = m["absolute"]
        if a.get("n"):
            lines.append(f"  {'absolute RMSE xy / z':<28} {_f(a['rmse_xy'], 3, ' m'):>14}  "
                         f"z {_f(a['rmse_z'], 3, ' m')} (includes the georeferencing offset)")
        for w in m.get("warnings", []):
            lines.append(f"  warning: {w}")
    c = res.get("cloud")
    if c:
        lines.append(f"cloud {c['path']} -> {c['reference_path']} ({c['n_estimate_used']} of "
                     f"{c['n_estimate']} points used, {_f(100 * c['overlap_fraction'], 1)} % where the "
                     f"reference has data)")
        lines.append(f"  {'median distance':<28} {_f(c['raw']['median'], 3, ' m'):>14}  "
                     f"NMAD {_f(c['raw']['nmad'])} m, 95 % {_f(c['raw']['p95'])} m")
        lines.append(f"  {'vertical offset':<28} {_f(c['vertical_offset'], 3, ' m'):>14}  "
                     f"mean {_f(c['vertical_offset_mean'])} m over {c['n_vertical']} points")
        if "aligned" in c:
            o = c["offset"]
            lines.append(f"  {'aligned median distance':<28} {_f(c['aligned']['median'], 3, ' m'):>14}  "
                         f"NMAD {_f(c['aligned']['nmad'])} m; offset dx {_f(o['dx'])} dy {_f(o['dy'])} "
                         f"dz {_f(o['dz'])} m")
        if c.get("crs_warning"):
            lines.append(f"  warning: {c['crs_warning']}")
    return "\n".join(lines)


def run(args: argparse.Namespace, progress: Progress) -> int:
    from ..io import json_ready, write_json_atomic

    res = evaluate(args, progress)
    if args.output:
        write_json_atomic(args.output, res)
    if args.json:
        json.dump(json_ready(res), sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_table(res))
    return 0
