"""``poses``: the final camera poses of a run as ``OUT/poses.json`` (machine-readable).

One record per frame that has a final pose::

    {"format": "zedmap-poses", "version": 1, "crs": "EPSG:32633",
     "origin": [x, y, z], "georeferenced": true, "metric": true,
     "conventions": "...",
     "frames": [{"name": "IMG_0001.JPG", "index": 0, "status": "window",
                 "R": [[...], [...], [...]],     # world-to-camera rotation
                 "C": [x, y, z],                 # camera centre, CRS metres
                 "yaw": ..., "pitch": ..., "roll": ...,   # degrees
                 "camera": {...},                # CameraModel at the file's own size
                 "clusters": [0, 1], "gnss": [x, y, z] or null}],
     "ground_control": ["GCP03", ...]}   # markers the georeference was fitted to

``zedmap evaluate --markers GCP_LIST --run OUT`` reads it
(:func:`zedmap_gis.metrics.read_poses`) and leaves the
``ground_control`` markers out of paper Eq. 4 (they are not independent checks).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from zedmap_gis.frames.intrinsics import camera_at_size
from zedmap_gis.geometry import ypr_from_rotation
from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.io import write_json_atomic
from zedmap_gis.model import CameraModel, Frame, Products
from zedmap_gis.products.cameras import window_cameras
from zedmap_gis.stages import Implementation, WriterParams

CONVENTIONS = (
    "C: camera centre in the project CRS (easting, northing, up; metres; the local frame of the "
    "run plus 'origin'); R: world-to-camera rotation, OpenCV camera frame (x right, y down, "
    "z forward), X_cam = R (X - C); camera: intrinsics at the image file's own size, pixels in OpenCV's "
    "convention (centre of the top-left pixel at 0, 0); yaw/pitch/roll in degrees as "
    "zedmap_gis.geometry.rotation_from_ypr (pitch -90 = nadir)"
)


def final_cameras(products: Products) -> dict[int, CameraModel]:
    """Each posed frame's camera at its file's own size (a resized copy's pixels, as a GCP
    list measures them): from the latest successful window that adjusted it (refined
    intrinsics), else the frame's own camera."""
    frames = {f.index: f for f in products.frames}
    cams = window_cameras(frames, products.windows)
    for i, cam in cams.items():
        f = frames.get(i)
        if f is not None and f.file_size is not None:
            cams[i] = camera_at_size(cam, *f.file_size)
    return cams


def poses_document(products: Products) -> dict[str, Any]:
    """The ``poses.json`` document of ``products`` (see the module docstring)."""
    lf = products.frame
    frames: dict[int, Frame] = {f.index: f for f in products.frames}
    cams = final_cameras(products)
    clusters_of: dict[int, list[int]] = {}
    for c in products.clusters:
        for i in c.frames:
            clusters_of.setdefault(i, []).append(c.id)
    records = []
    for i in sorted(products.poses):
        pose = products.poses[i]
        frame = frames.get(i)
        cam = cams.get(i)
        if cam is None:
            continue  # a pose without intrinsics cannot be used for measuring
        C = lf.to_crs(np.asarray(pose.C, dtype=float)[None])[0]
        yaw, pitch, roll = ypr_from_rotation(pose.R)
        gnss = None
        if frame is not None and frame.position is not None:
            gnss = lf.to_crs(np.asarray(frame.position, dtype=float)[None])[0].tolist()
        records.append({
            "name": frame.name if frame is not None else f"frame_{i}",
            "index": int(i),
            "status": products.frame_status.get(i, "unknown"),
            "R": np.asarray(pose.R, dtype=float).tolist(),
            "C": C.tolist(),
            "yaw": yaw,
            "pitch": pitch,
            "roll": roll,
            "camera": cam.to_dict(),
            "clusters": clusters_of.get(i, []),
            "gnss": gnss,
            "capture_time": frame.capture_time.isoformat() if frame is not None and frame.capture_time else None,
        })
    return {
        "format": "zedmap-poses",
        "version": 1,
        "crs": lf.crs,
        "origin": np.asarray(lf.origin, dtype=float).tolist(),
        "georeferenced": bool(lf.georeferenced),
        "metric": bool(lf.metric),
        "preview": bool(products.preview),
        "conventions": CONVENTIONS,
        "ground_control": sorted(((products.report.get("georef") or {}).get("control") or {}).get("names") or []),
        "frames": records,
    }


def markers_list(context: Any) -> str | None:
    """The run's markers GCP list (``input.markers`` of the stage context's config), or None."""
    cfg = getattr(context, "config", None) or {}
    return (cfg.get("input") or {}).get("markers") or None


def evaluate_run_markers(products: Products, gcp_path: str | Path, min_separation: float = 1.0) -> dict[str, Any]:
    """Paper Eq. 4 on the run's final poses (:func:`zedmap_gis.metrics.evaluate_markers` of the
    GCP list at ``gcp_path`` against :func:`poses_document`); ``min_separation`` in metres."""
    from zedmap_gis.metrics import evaluate_markers, parse_gcp_list
    from zedmap_gis.metrics.markers import pose_set_from_document

    gcp = parse_gcp_list(gcp_path)
    poses = pose_set_from_document(poses_document(products))
    return evaluate_markers(gcp, poses, min_separation=min_separation)


class PosesWriter:
    """Writes ``OUT/poses.json`` (atomically)."""

    def __init__(self, params: WriterParams, context: Any = None) -> None:
        self.params = params
        self.context = context

    def write(self, products: Products, out_dir: Path) -> list[Path]:
        return [write_json_atomic(Path(out_dir) / "poses.json", poses_document(products))]


@hookimpl
def zedmap_gis_writers() -> list[Implementation]:
    return [
        Implementation(
            name="poses",
            stage="writer",
            factory=PosesWriter,
            summary="poses.json: every frame's final pose (R, C in CRS metres) and camera, for zedmap evaluate.",
        )
    ]
