"""The ground that two or more frames see, and the fraction of it a DSM covers.

Each posed frame's image border (distorted pixels, so a wide lens's bulging
edges count) is cast from its pose onto a ground plane at the median ground
height; the ground two or more frames see is the union of the pairwise
intersections of these footprints (shapely polygons, metres, in the plane's
2D coordinates: easting and northing for the horizontal plane of the project
frame or CRS). A DSM covers the valid cells whose centre lies in that area:
``fraction = valid cells inside x cell area / area`` (area outside the DSM's
grid counts as uncovered). Stereo needs two views, so this is the ground a
DSM can be asked to cover.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from shapely import STRtree, union_all
from shapely.geometry import GeometryCollection, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from ..errors import ZedmapError
from ..model import CameraModel, Pose, Raster
from .heights import heights_of
from .masks import polygon_mask

# A border ray that meets the ground farther than this many times the camera's height
# above it (about 84 degrees off the plane's normal) makes no usable footprint.
MAX_RANGE_FACTOR = 10.0
# Border pixels per image side cast onto the ground (distortion bends the sides).
BORDER_PER_SIDE = 8


@dataclass(frozen=True)
class GroundPlane:
    """The plane ``normal . x = height`` (metres) with a 2D basis ``e1``, ``e2`` in it.

    :meth:`horizontal` (normal +z, basis x, y) serves the project frame and the CRS;
    a reconstruction's model frame without GNSS may need another normal.
    """

    normal: np.ndarray
    height: float
    e1: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    e2: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))

    @classmethod
    def horizontal(cls, z: float) -> GroundPlane:
        """The plane ``z = z`` (metres); 2D coordinates are x and y."""
        return cls(np.array([0.0, 0.0, 1.0]), float(z))

    @classmethod
    def with_normal(cls, normal: np.ndarray, height: float) -> GroundPlane:
        """The plane ``normal . x = height`` (``normal`` pointing up, towards the cameras)."""
        n = np.asarray(normal, dtype=float)
        norm = float(np.linalg.norm(n))
        n = n / norm
        if n[2] > 0.999:
            return cls.horizontal(float(height) / norm / n[2])
        e1 = np.cross([0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0], n)
        e1 /= np.linalg.norm(e1)
        return cls(n, float(height) / norm, e1, np.cross(n, e1))

    def to_2d(self, points: np.ndarray) -> np.ndarray:
        """Points (N, 3) to their plane coordinates (N, 2), metres."""
        p = np.asarray(points, dtype=float)
        return np.column_stack([p @ self.e1, p @ self.e2])


def frame_footprint(
    pose: Pose, camera: CameraModel, plane: GroundPlane, per_side: int = BORDER_PER_SIDE,
    max_range_factor: float = MAX_RANGE_FACTOR,
) -> Polygon | None:
    """The ground a frame sees: its image border cast from ``pose`` onto ``plane`` (2D polygon, metres).

    ``None`` when the camera is not above the plane or a border ray misses it or meets it
    farther than ``max_range_factor`` times the camera's height above it (an oblique frame
    seeing the horizon has no bounded footprint).
    """
    rays = camera.pixel_rays(camera.border_pixels(per_side)) @ np.asarray(pose.R, dtype=float)
    C = np.asarray(pose.C, dtype=float)
    above = float(plane.normal @ C) - plane.height
    down = rays @ plane.normal
    if above <= 0 or np.any(down >= -1e-9):
        return None
    t = above / -down
    if np.any(t * np.linalg.norm(rays, axis=1) > max_range_factor * above):
        return None
    poly = Polygon(plane.to_2d(C[None, :] + t[:, None] * rays))
    if not poly.is_valid:
        poly = poly.buffer(0)
    if isinstance(poly, MultiPolygon):
        poly = max(poly.geoms, key=lambda g: g.area)
    return poly if isinstance(poly, Polygon) and not poly.is_empty else None


def footprints(
    poses: Mapping[Any, Pose], cameras: Mapping[Any, CameraModel] | CameraModel, plane: GroundPlane,
) -> dict[Any, Polygon]:
    """:func:`frame_footprint` of each posed frame with a camera (one camera for all, or one each);
    frames without a footprint are left out."""
    out = {}
    for key, pose in poses.items():
        cam = cameras if isinstance(cameras, CameraModel) else cameras.get(key)
        if cam is None:
            continue
        fp = frame_footprint(pose, cam, plane)
        if fp is not None:
            out[key] = fp
    return out


def multi_view_area(polygons: Iterable[BaseGeometry], min_views: int = 2) -> BaseGeometry:
    """The ground at least ``min_views`` (1 or 2) of ``polygons`` cover: their union, or the
    union of their pairwise intersections (found with an STR tree, so a long flight's
    footprints are not all intersected with each other)."""
    polys = [p for p in polygons if p is not None and not p.is_empty]
    if min_views not in (1, 2):
        raise ZedmapError(f"min_views must be 1 or 2, not {min_views}")
    if not polys:
        return GeometryCollection()
    if min_views == 1:
        return union_all(polys)
    tree = STRtree(polys)
    parts = []
    for i, j in np.asarray(tree.query(polys, predicate="intersects")).T:
        if i < j:
            parts.append(polys[i].intersection(polys[j]))
    parts = [p for p in parts if p.area > 0]
    return union_all(parts) if parts else GeometryCollection()


def dsm_fraction(dsm: Raster, area: BaseGeometry) -> dict[str, float]:
    """The fraction of ``area`` (a polygon in the DSM's CRS, metres) that ``dsm``'s valid cells cover.

    ``fraction = valid cells whose centre lies in the area x cell area / area``, at most 1;
    ground outside the DSM's grid counts as uncovered.
    """
    t = dsm.transform
    cell_area = abs(t.a * t.e - t.b * t.d)
    if area.is_empty or area.area <= 0:
        return {"area_m2": 0.0, "covered_m2": 0.0, "fraction": float("nan")}
    _, valid = heights_of(dsm)
    inside = polygon_mask(area, t, valid.shape)
    covered = float((inside & valid).sum()) * cell_area
    return {"area_m2": float(area.area), "covered_m2": covered,
            "fraction": min(1.0, covered / float(area.area))}


def seen_ground_coverage(
    poses: Mapping[Any, Pose], cameras: Mapping[Any, CameraModel] | CameraModel, dsm: Raster,
    ground_z: float | None = None,
) -> dict[str, Any]:
    """How much of the ground two or more frames see the DSM covers.

    ``poses`` in the DSM's CRS (metres, z up); the ground plane is horizontal at
    ``ground_z`` (default: the median of the DSM's valid heights). Returns a JSON-ready
    dict: ``fraction`` (0 to 1), ``area_m2`` (the ground two or more frames see),
    ``covered_m2``, ``seen_m2`` (the union of the footprints), ``ground_z``, ``frames``
    (posed frames given) and ``frames_without_footprint``.
    """
    if ground_z is None:
        z, valid = heights_of(dsm)
        if not valid.any():
            raise ZedmapError("the DSM has no valid cell: no ground height for the footprints")
        ground_z = float(np.median(z[valid]))
    fps = footprints(poses, cameras, GroundPlane.horizontal(ground_z))
    area = multi_view_area(fps.values(), 2)
    out: dict[str, Any] = {
        "definition": "fraction of the ground two or more frames see (image borders cast from the solved "
                      "poses onto the median ground height) that valid DSM cells cover",
        "ground_z": float(ground_z),
        "frames": len(poses),
        "frames_without_footprint": len(poses) - len(fps),
        "seen_m2": float(multi_view_area(fps.values(), 1).area),
    }
    out.update(dsm_fraction(dsm, area))
    return out


def run_coverage(run_dir: str | Path, include_fallback: bool = False) -> dict[str, Any]:
    """:func:`seen_ground_coverage` of a finished run from its ``poses.json`` and ``dsm.tif``.

    Frames whose status is ``fallback`` (GNSS-only poses of a failed window) are left out
    unless ``include_fallback``; their count is ``frames_fallback_left_out``.
    """
    from ..io import read_raster

    run = Path(run_dir)
    poses_path, dsm_path = run / "poses.json", run / "dsm.tif"
    for p in (poses_path, dsm_path):
        if not p.is_file():
            raise ZedmapError("not found (the run has no products?)", p)
    try:
        doc = json.loads(poses_path.read_text(encoding="utf-8"))
        records = doc["frames"]
        poses, cams, fallback = {}, {}, 0
        for r in records:
            if r.get("status") == "fallback" and not include_fallback:
                fallback += 1
                continue
            poses[r["name"]] = Pose(R=np.asarray(r["R"], float).reshape(3, 3), C=np.asarray(r["C"], float))
            cams[r["name"]] = CameraModel.from_dict(r["camera"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ZedmapError(f"cannot read poses ({type(exc).__name__}: {exc})", poses_path) from None
    out = seen_ground_coverage(poses, cams, read_raster(dsm_path))
    out["frames_fallback_left_out"] = fallback
    return out
