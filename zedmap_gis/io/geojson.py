"""GeoJSON layers: cluster footprints and camera positions.

Georeferenced runs write RFC 7946 GeoJSON (WGS84 longitude/latitude), which
GDAL, QGIS and web maps read without any CRS guesswork; every feature also
carries its projected coordinates and the project CRS as properties. Runs
without GNSS write local coordinates (metres) with ``"crs": null`` in the
collection's metadata.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, mapping

from ..model import Cluster, Frame, LocalFrame, Pose
from .atomic import write_json_atomic


def _to_output(geom: Any, local_frame: LocalFrame | None) -> Any:
    """Local-frame shapely geometry to WGS84 lon/lat (or unchanged without a CRS)."""
    if local_frame is None or local_frame.crs is None:
        return geom
    from pyproj import Transformer

    tr = Transformer.from_crs(local_frame.crs, "EPSG:4326", always_xy=True)
    ox, oy = float(local_frame.origin[0]), float(local_frame.origin[1])

    def to_lonlat(xy: np.ndarray) -> np.ndarray:
        lon, lat = tr.transform(xy[:, 0] + ox, xy[:, 1] + oy)
        return np.column_stack([lon, lat])

    return shapely.transform(geom, to_lonlat)


def feature_collection(
    features: list[dict[str, Any]], name: str, local_frame: LocalFrame | None, **meta: Any
) -> dict[str, Any]:
    """A named FeatureCollection whose ``zedmap`` member holds the project CRS, origin (CRS
    metres) and georeferencing flag of ``local_frame``, then ``meta``."""
    return {
        "type": "FeatureCollection",
        "name": name,
        "zedmap": {
            "project_crs": local_frame.crs if local_frame else None,
            "origin": local_frame.origin.tolist() if local_frame is not None else None,
            "georeferenced": bool(local_frame and local_frame.georeferenced),
            **meta,
        },
        "features": features,
    }


def clusters_features(
    clusters: list[Cluster], frames: dict[int, Frame], local_frame: LocalFrame | None
) -> list[dict[str, Any]]:
    """One polygon feature per frame footprint, with its cluster and window role."""
    feats = []
    for c in clusters:
        for i in c.frames:
            fp = c.footprints.get(i)
            frame = frames.get(i)
            if fp is None or frame is None or not isinstance(fp, Polygon) or fp.is_empty:
                continue
            props = {
                "cluster": c.id,
                "frame": frame.name,
                "index": i,
                "in_window": i in c.window,
                "middle": i == c.middle,
                "role": "middle" if i == c.middle else ("window" if i in c.window else "member"),
                "overlap_with_first": round(float(c.overlaps.get(i, float("nan"))), 4)
                if i in c.overlaps
                else None,
                "close_reason": c.reason,
                "project_crs": local_frame.crs if local_frame else None,
            }
            feats.append({"type": "Feature", "properties": props, "geometry": mapping(_to_output(fp, local_frame))})
    return feats


def write_clusters_geojson(
    path: Path, clusters: list[Cluster], frames: dict[int, Frame], local_frame: LocalFrame | None
) -> Path:
    """Write ``clusters.geojson`` (footprints, cluster ids, BA window marked), atomically."""
    return write_json_atomic(
        path, feature_collection(clusters_features(clusters, frames, local_frame), "clusters", local_frame)
    )


def cameras_features(
    frames: dict[int, Frame],
    poses: dict[int, Pose],
    status: dict[int, str],
    footprints: dict[int, Polygon],
    local_frame: LocalFrame | None,
) -> list[dict[str, Any]]:
    """Camera centres (points) and footprints (polygons) with per-frame status."""
    feats = []
    for i in sorted(frames):
        frame = frames[i]
        pose = poses.get(i)
        if pose is not None:
            c = np.asarray(pose.C, dtype=float)
        elif frame.position is not None:
            c = np.asarray(frame.position, dtype=float)
        else:
            continue
        crs_xyz = local_frame.to_crs(c[None])[0] if local_frame is not None else c
        props = {
            "frame": frame.name,
            "index": i,
            "status": status.get(i, "unused"),
            "x": float(crs_xyz[0]),
            "y": float(crs_xyz[1]),
            "z": float(crs_xyz[2]),
            "project_crs": local_frame.crs if local_frame else None,
            "capture_time": frame.capture_time.isoformat() if frame.capture_time else None,
        }
        feats.append({"type": "Feature", "properties": {**props, "kind": "centre"},
                      "geometry": mapping(_to_output(Point(c[0], c[1]), local_frame))})
        fp = footprints.get(i)
        if fp is not None and not fp.is_empty:
            feats.append({"type": "Feature", "properties": {**props, "kind": "footprint"},
                          "geometry": mapping(_to_output(fp, local_frame))})
    return feats


def markers_features(markers: dict[str, dict[str, Any]], local_frame: LocalFrame | None) -> list[dict[str, Any]]:
    """One point feature per marker at its reference position (``reference``: x, y, z in the
    project CRS, metres), with the record's other scalar fields as properties (role,
    views, ``dx``/``dy``/``dz`` estimate minus reference in metres, reprojection pixels)."""
    feats = []
    origin = local_frame.origin if local_frame is not None else np.zeros(3)
    for name in sorted(markers):
        rec = markers[name]
        ref = np.asarray(rec["reference"], dtype=float)
        local = ref - origin
        props: dict[str, Any] = {"name": name, "x": float(ref[0]), "y": float(ref[1]), "z": float(ref[2]),
                                 "project_crs": local_frame.crs if local_frame else None}
        props.update({k: v for k, v in rec.items()
                      if k != "reference" and (v is None or isinstance(v, (str, int, float, bool)))})
        feats.append({"type": "Feature", "properties": props,
                      "geometry": mapping(_to_output(Point(local[0], local[1]), local_frame))})
    return feats


def write_markers_geojson(path: Path, markers: dict[str, dict[str, Any]], local_frame: LocalFrame | None) -> Path:
    """Write ``markers.geojson`` (see :func:`markers_features`), atomically."""
    return write_json_atomic(path, feature_collection(markers_features(markers, local_frame), "markers", local_frame))


def write_cameras_geojson(
    path: Path,
    frames: dict[int, Frame],
    poses: dict[int, Pose],
    status: dict[int, str],
    footprints: dict[int, Polygon],
    local_frame: LocalFrame | None,
) -> Path:
    """Write ``cameras.geojson``, atomically."""
    feats = cameras_features(frames, poses, status, footprints, local_frame)
    return write_json_atomic(path, feature_collection(feats, "cameras", local_frame))
