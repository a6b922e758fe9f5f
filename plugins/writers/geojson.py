"""``geojson``: ``cameras.geojson`` (centres + footprints, per-frame status), ``clusters.geojson``
and, when the run has ground control points or markers, ``markers.geojson``.

Georeferenced runs write WGS84 longitude/latitude (RFC 7946) with projected
coordinates as properties; local runs write local metres (see
:mod:`zedmap_gis.io.geojson`). Camera features also say whether the frame
got a depth map and of which cluster it is the middle frame.

``markers.geojson``: one point per marker of the ground-control list
(``control.gcp``) and of the markers list (``input.markers``), at its
surveyed position, with its ``role`` (``control``, ``rejected control``,
``check`` or ``unmeasured``), its views and ``dx`` / ``dy`` / ``dz``
(metres): for control points their residual after the georeferencing fit,
for check points the triangulated position minus the surveyed one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from zedmap_gis.errors import ZedmapError
from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.io import write_json_atomic
from zedmap_gis.io.geojson import cameras_features, feature_collection, write_clusters_geojson, write_markers_geojson
from zedmap_gis.model import Products
from zedmap_gis.stages import Implementation, WriterParams

from .poses import evaluate_run_markers, markers_list

# Frame status values of cameras.geojson (see zedmap_gis.products.cameras).
STATUS_VALUES = ("window", "anchor", "localized", "fallback", "member", "unused")


class GeojsonWriter:
    """Writes the camera and cluster layers of a run."""

    def __init__(self, params: WriterParams, context: Any = None) -> None:
        self.params = params
        self.context = context

    def _markers(self, products: Products) -> dict[str, dict[str, Any]]:
        """Every marker of the control and markers lists with its role and errors (metres)."""
        out: dict[str, dict[str, Any]] = {}
        control = (products.report.get("georef") or {}).get("control") or {}
        crs = products.frame.crs if products.frame.georeferenced else None
        if control.get("gcp") and control.get("markers"):
            from zedmap_gis.metrics import parse_gcp_list

            ref = parse_gcp_list(control["gcp"]).to_crs(crs)
            for name, rec in control["markers"].items():
                role = {"control": "control", "rejected": "rejected control"}.get(rec.get("status"), "unmeasured")
                out[name] = {"reference": ref[name].tolist(), "role": role, "n_views": rec.get("n_views"),
                             "dx": rec.get("dx"), "dy": rec.get("dy"), "dz": rec.get("dz"),
                             "reprojection_px": rec.get("reprojection_px"), "note": rec.get("reason")}
        path = markers_list(self.context)
        if path and products.frame.georeferenced:  # else the markers' coordinates are not the run's
            ev = evaluate_run_markers(products, path)
            for name, rec in ev["markers"].items():
                if rec["status"] == "control" and name in out:
                    continue  # its fit residual is already there
                err = rec.get("error") or [None, None, None]
                out[name] = {"reference": rec["reference"],
                             "role": {"measured": "check"}.get(rec["status"], rec["status"]),
                             "n_views": rec.get("n_views"), "dx": err[0], "dy": err[1], "dz": err[2],
                             "reprojection_px": rec.get("reprojection_px"), "note": rec.get("reason")}
        return out

    def write(self, products: Products, out_dir: Path) -> list[Path]:
        """Write ``cameras.geojson`` and ``clusters.geojson`` (nothing for previews); returns the paths."""
        if products.preview:
            return []
        out_dir = Path(out_dir)
        frame = products.frame
        frames = {f.index: f for f in products.frames}
        feats = cameras_features(frames, products.poses, products.frame_status, products.footprints, frame)
        middles = {c.middle: c.id for c in products.clusters}
        depth = {rec["frame"] for rec in products.report.get("depth_maps", [])}
        for f in feats:
            props = f["properties"]
            i = props["index"]
            props["middle_of_cluster"] = middles.get(i)
            props["depth_map"] = i in depth
            status = props["status"]
            if status in ("window", "anchor"):
                props["pose_source"] = "bundle adjustment"
            elif status == "localized":
                props["pose_source"] = "PnP on its window's tie-points"
            elif status == "fallback":
                props["pose_source"] = "gnss/metadata (window failed)"
            else:
                props["pose_source"] = "none (gnss position)"
        collection = feature_collection(feats, "cameras", frame, metric=bool(frame.metric),
                                        status_values=list(STATUS_VALUES))
        cams = write_json_atomic(out_dir / "cameras.geojson", collection)
        clus = write_clusters_geojson(out_dir / "clusters.geojson", products.clusters, frames, frame)
        written = [cams, clus]
        try:
            markers = self._markers(products)
        except ZedmapError as exc:  # a bad markers file is reported by the report writer too
            log = getattr(self.context, "log", None)
            if log is not None:
                log("markers_layer_failed", level="warning", message=f"markers.geojson not written: {exc}")
            markers = {}
        if markers:
            written.append(write_markers_geojson(out_dir / "markers.geojson", markers, frame))
        return written


@hookimpl
def zedmap_gis_writers() -> list[Implementation]:
    return [
        Implementation(
            name="geojson",
            stage="writer",
            factory=GeojsonWriter,
            summary="cameras.geojson (centres, footprints, per-frame status), clusters.geojson, and "
                    "markers.geojson (control and check points with their errors) when markers are given.",
        )
    ]
