"""``geojson``: ``cameras.geojson`` (centres + footprints, per-frame status) and ``clusters.geojson``.

Georeferenced runs write WGS84 longitude/latitude (RFC 7946) with projected
coordinates as properties; local runs write local metres (see
:mod:`zedmap_gis.io.geojson`). Camera features also say whether the frame
got a depth map and of which cluster it is the middle frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.io.atomic import write_json_atomic
from zedmap_gis.io.geojson import cameras_features, write_clusters_geojson
from zedmap_gis.model import Products
from zedmap_gis.stages import Implementation, WriterParams


class GeojsonWriter:
    """Writes the camera and cluster layers of a run."""

    def __init__(self, params: WriterParams, context: Any = None) -> None:
        self.params = params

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
        collection = {
            "type": "FeatureCollection",
            "name": "cameras",
            "zedmap": {
                "project_crs": frame.crs,
                "origin": frame.origin.tolist(),
                "georeferenced": bool(frame.georeferenced),
                "metric": bool(frame.metric),
                "status_values": ["window", "anchor", "localized", "fallback", "member", "unused"],
            },
            "features": feats,
        }
        cams = write_json_atomic(out_dir / "cameras.geojson", collection)
        clus = write_clusters_geojson(out_dir / "clusters.geojson", products.clusters, frames, frame)
        return [cams, clus]


@hookimpl
def zedmap_gis_writers() -> list[Implementation]:
    return [
        Implementation(
            name="geojson",
            stage="writer",
            factory=GeojsonWriter,
            summary="cameras.geojson (centres, footprints, per-frame status) and clusters.geojson.",
        )
    ]
