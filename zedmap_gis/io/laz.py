"""LAZ point clouds (LAS 1.4, point format 7: XYZ + RGB) via laspy + lazrs."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import laspy
import numpy as np
from pyproj import CRS

from .atomic import atomic_path


def write_laz(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    crs: str | None = None,
    scale: float = 0.001,
    note: str | None = None,
) -> Path:
    """Write points (N, 3) in CRS metres (float64) and RGB (N, 3) uint8 as LAZ.

    Scales are ``scale`` metres (1 mm by default); offsets are the rounded
    minimum so that integer coordinates stay small. The CRS is stored as WKT
    (OGC WKT VLR, as LAS 1.4 requires). ``note`` (optional) is stored as a
    text VLR (user id ``zedmap_gis``, record 1), e.g. to say that a cloud
    without CRS is in a local frame. (:func:`write_laz_chunks` with one chunk.)
    """
    points = np.asarray(points, dtype=np.float64)
    mins = points.min(axis=0) if len(points) else np.zeros(3)
    return write_laz_chunks(path, [(points, colors)], mins, crs=crs, scale=scale, note=note)


def write_laz_chunks(
    path: str | Path,
    chunks: Iterable[tuple[np.ndarray, np.ndarray | None]],
    mins: np.ndarray,
    crs: str | None = None,
    scale: float = 0.001,
    note: str | None = None,
) -> Path:
    """Write a cloud given in chunks of (points (N, 3) CRS metres, RGB (N, 3) uint8 or None) as LAZ,
    streaming: one chunk in memory at a time, compressed as it comes.

    ``mins`` is the cloud's minimum (x, y, z), known beforehand: the offsets
    are its floor (every coordinate must be at or above it). Otherwise as
    :func:`write_laz`; the file appears under ``path`` only once complete.
    """
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.floor(np.asarray(mins, dtype=np.float64))
    header.scales = np.array([scale, scale, scale])
    if crs:
        header.add_crs(CRS.from_user_input(crs))
    if note:
        header.vlrs.append(laspy.VLR(user_id="zedmap_gis", record_id=1, description=note[:32],
                                     record_data=note.encode("utf-8")))
    with atomic_path(path) as tmp, laspy.open(str(tmp), mode="w", header=header, do_compress=True,
                    laz_backend=laspy.LazBackend.Lazrs) as writer:
        for points, colors in chunks:
            points = np.asarray(points, dtype=np.float64)
            if len(points) == 0:
                continue
            rec = laspy.ScaleAwarePointRecord.zeros(len(points), header=header)
            rec.x, rec.y, rec.z = points[:, 0], points[:, 1], points[:, 2]
            if colors is not None and len(colors):
                c = np.asarray(colors).astype(np.uint16) * 257  # 8-bit to the 16-bit LAS range
                rec.red, rec.green, rec.blue = c[:, 0], c[:, 1], c[:, 2]
            writer.write_points(rec)
    return Path(path)


def read_laz(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, str | None]:
    """Read a LAS/LAZ file: (points (N, 3) float64, RGB (N, 3) uint8 or None, CRS WKT)."""
    las = laspy.read(str(path))
    pts = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    rgb = None
    if {"red", "green", "blue"} <= set(las.point_format.dimension_names):
        rgb16 = np.column_stack([las.red, las.green, las.blue])
        rgb = (rgb16 // 257 if rgb16.max() > 255 else rgb16).astype(np.uint8)
    crs = las.header.parse_crs()
    return pts, rgb, crs.to_wkt() if crs is not None else None
