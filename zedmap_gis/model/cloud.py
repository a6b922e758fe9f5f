"""Fused point clouds (in memory or in chunks on disk) and the products the writers get."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Pose
from .frame import Frame, LocalFrame
from .window import Cluster, WindowResult


# --------------------------------------------------------------------------
# Fusion and products
# --------------------------------------------------------------------------
@dataclass
class PointCloud:
    """Points (N, 3) float64 in the local world frame (metres), RGB uint8 (N, 3).

    A fuser's output is in the model frame (see :mod:`zedmap_gis.georef`) until
    the products georeference it. ``info`` holds JSON-ready statistics of
    whoever made the cloud (e.g. the fuser's voxel size and block counts).
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


class CloudChunks:
    """A point cloud as a sequence of :class:`PointCloud` chunks, for clouds of any size.

    With a ``directory`` every appended chunk is written there (uncompressed
    ``chunk_NNNNN.npz``: points float64 metres, RGB uint8, normals float32)
    and read back one at a time when iterated, so a long flight's cloud never
    has to fit in memory; without one the chunks stay in memory. The frame
    (model or local, metres) is whatever its producer says. ``len`` is the
    total number of points, ``bounds`` their (min xyz, max xyz), ``info``
    JSON-ready statistics of the producer. A directory is emptied of old
    chunks when the store is made.

    A store only grows: a chunk never changes once appended. ``lineage``
    names a store and the views made from it by :meth:`with_chunk`, and
    ``settled`` says how many leading chunks belong to that lineage (all of
    a store's own; a view's extra chunk does not), so that a consumer such as
    the live preview can tell which chunks it has already seen.
    """

    def __init__(self, directory: str | Path | None = None, info: dict[str, Any] | None = None) -> None:
        self.directory = Path(directory) if directory is not None else None
        self.info: dict[str, Any] = dict(info or {})
        self._items: list[PointCloud | Path] = []
        self._count = 0
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        self.lineage = uuid.uuid4().hex
        self._view_of: int | None = None  # chunks shared with the store a view was made from
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)
            for old in self.directory.glob("chunk_*.npz"):
                old.unlink()

    def append(self, cloud: PointCloud, file: Path | None = None) -> None:
        """Add a chunk (nothing for an empty one); on disk it is written before this returns.

        ``file``: a chunk file of another store holding exactly ``cloud``; it is
        moved into this store's directory instead of written again (that store
        must not read it afterwards)."""
        n = len(cloud.points)
        if n == 0:
            return
        pts = np.asarray(cloud.points, dtype=np.float64)
        self._lo = np.minimum(self._lo, pts.min(axis=0))
        self._hi = np.maximum(self._hi, pts.max(axis=0))
        self._count += n
        if self.directory is None:
            self._items.append(cloud)
            return
        path = self.directory / f"chunk_{len(self._items):05d}.npz"
        if file is not None:
            os.replace(file, path)
            self._items.append(path)
            return
        arrays = {"points": pts}
        if cloud.colors is not None:
            arrays["colors"] = np.asarray(cloud.colors, dtype=np.uint8)
        if cloud.normals is not None:
            arrays["normals"] = np.asarray(cloud.normals, dtype=np.float32)
        np.savez(path, **arrays)
        self._items.append(path)

    def __len__(self) -> int:
        return self._count

    @property
    def chunk_count(self) -> int:
        return len(self._items)

    @property
    def settled(self) -> int:
        """Leading chunks that belong to :attr:`lineage` (and will not change)."""
        return len(self._items) if self._view_of is None else self._view_of

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(min xyz, max xyz) of all points (metres), ``None`` when empty."""
        return (self._lo.copy(), self._hi.copy()) if self._count else None

    def __iter__(self) -> Iterator[PointCloud]:
        for cloud, _ in self.entries():
            yield cloud

    def entries(self) -> Iterator[tuple[PointCloud, Path | None]]:
        """Each chunk with its file (``None`` for one kept in memory)."""
        for i, item in enumerate(self._items):
            yield self.chunk(i), (item if isinstance(item, Path) else None)

    def chunk(self, i: int) -> PointCloud:
        """Chunk ``i`` (read from its file when on disk)."""
        item = self._items[i]
        if isinstance(item, PointCloud):
            return item
        with np.load(item) as z:
            return PointCloud(points=z["points"], colors=z["colors"] if "colors" in z.files else None,
                              normals=z["normals"] if "normals" in z.files else None)

    def with_chunk(self, cloud: PointCloud, info: dict[str, Any] | None = None) -> CloudChunks:
        """A new in-memory store sharing this one's chunks (files included) plus ``cloud``."""
        out = CloudChunks(None, info if info is not None else self.info)
        out._items = list(self._items)
        out._count, out._lo, out._hi = self._count, self._lo.copy(), self._hi.copy()
        out.lineage, out._view_of = self.lineage, self.settled
        out.append(cloud)
        return out

    def load(self) -> PointCloud:
        """All chunks concatenated into one in-memory cloud (it must fit in memory)."""
        parts = list(self)
        if not parts:
            return PointCloud(points=np.zeros((0, 3)), info=self.info)

        def cat(name: str) -> np.ndarray | None:
            arrays = [getattr(p, name) for p in parts]
            return None if any(a is None for a in arrays) else np.concatenate(arrays)

        return PointCloud(points=np.concatenate([p.points for p in parts]), colors=cat("colors"),
                          normals=cat("normals"), info=self.info)

    def discard(self) -> None:
        """Forget every chunk and delete the chunk files (and the directory, once empty)."""
        for item in self._items:
            if isinstance(item, Path):
                item.unlink(missing_ok=True)
        if self.directory is not None and self.directory.is_dir() and not any(self.directory.iterdir()):
            self.directory.rmdir()
        self._items.clear()
        self._count = 0
        self._lo, self._hi = np.full(3, np.inf), np.full(3, -np.inf)
        self.lineage, self._view_of = uuid.uuid4().hex, None


def cloud_chunks(cloud: PointCloud | CloudChunks) -> Iterator[PointCloud]:
    """The chunks of either kind of cloud (a :class:`PointCloud` is one chunk)."""
    if isinstance(cloud, PointCloud):
        if len(cloud.points):
            yield cloud
        return
    yield from cloud


@dataclass
class Raster:
    """A north-up raster on the project grid.

    ``data`` is (bands, rows, cols); ``transform`` an affine.Affine in CRS
    metres (not local: products are written in the CRS); ``nodata`` the fill
    value (``None`` for an alpha band), ``crs`` a string pyproj understands.
    """

    data: np.ndarray
    transform: Any
    crs: str | None
    nodata: float | None = None
    band_names: tuple[str, ...] = ()
    tags: dict[str, str] = field(default_factory=dict)


@dataclass
class Products:
    """Everything the writers turn into files.

    ``cloud`` is the final cloud in the local frame (metres): from the
    pipeline a :class:`CloudChunks` store (iterate it, or use
    :func:`cloud_chunks`, which takes either kind; :meth:`CloudChunks.load`
    only when it fits in memory).
    """

    frame: LocalFrame
    dsm: Raster | None = None
    dsm_count: Raster | None = None
    ortho: Raster | None = None
    cloud: PointCloud | CloudChunks | None = None
    frames: list[Frame] = field(default_factory=list)
    poses: dict[int, Pose] = field(default_factory=dict)
    frame_status: dict[int, str] = field(default_factory=dict)
    clusters: list[Cluster] = field(default_factory=list)
    windows: list[WindowResult] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)
    preview: bool = False
    footprints: dict[int, Any] = field(default_factory=dict)  # frame -> shapely Polygon, local metres
