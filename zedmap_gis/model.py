"""The data model passed between stages: plain data classes, no behaviour hidden.

Units and frames (see :mod:`zedmap_gis.geometry` for the conventions):
metres in the project's local world frame (project CRS minus
:attr:`LocalFrame.origin`), pixels in OpenCV's convention, world-to-camera
rotations ``R`` with camera centres ``C``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import distort_normalized, undistort_normalized


# --------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with Brown-Conrady distortion (OpenCV's five terms).

    ``fx, fy, cx, cy`` are in pixels of an image ``width`` x ``height``; the
    distortion terms act on normalised coordinates as in OpenCV.
    ``source`` says where the intrinsics came from (``"file"``, ``"exif-35mm"``,
    ``"exif-sensor-table"``, ``"simulator"``, ...); ``guessed`` is true when they
    were derived from EXIF rather than calibrated.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    source: str = "file"
    guessed: bool = False

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (pixels)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=float
        )

    @property
    def dist(self) -> np.ndarray:
        """Distortion vector in OpenCV order (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def scaled(self, scale: float) -> CameraModel:
        """The same camera for the image resized by ``scale`` (pixel-centre convention)."""
        w = max(1, int(round(self.width * scale)))
        h = max(1, int(round(self.height * scale)))
        sx, sy = w / self.width, h / self.height
        return dataclasses.replace(
            self,
            width=w,
            height=h,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def scaled_to_width(self, width: int) -> CameraModel:
        """The same camera resized so that the image is ``width`` pixels wide."""
        return self.scaled(width / self.width)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) to distorted pixel coordinates (N, 2)."""
        p = np.asarray(points_cam, dtype=float)
        xn = p[:, :2] / p[:, 2:3]
        if self.has_distortion:
            xn = distort_normalized(xn, self.k1, self.k2, self.p1, self.p2, self.k3)
        return np.column_stack([self.fx * xn[:, 0] + self.cx, self.fy * xn[:, 1] + self.cy])

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to undistorted normalised rays (N, 3) with z = 1.

        Many points (whole images) are undistorted by OpenCV's iterative
        ``undistortImagePoints`` (about 10x faster; round trip better than 1e-5 px),
        few by the pure-numpy fixed-point iteration.
        """
        uv = np.asarray(uv, dtype=float)
        if self.has_distortion and len(uv) >= 2000:
            import cv2

            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-14)
            p = cv2.undistortImagePoints(uv.reshape(-1, 1, 2), self.K, self.dist, crit).reshape(-1, 2)
            xu = np.column_stack([(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy])
        else:
            xd = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
            xu = undistort_normalized(xd, self.k1, self.k2, self.p1, self.p2, self.k3)
        return np.column_stack([xu, np.ones(len(xu))])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraModel:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def pixel_ray_grid(camera: CameraModel) -> np.ndarray:
    """Undistorted rays (H, W, 3), z = 1, of every pixel centre of ``camera`` (read-only, float32).

    The ray of pixel (u, v) is ``out[v, u]`` in the camera frame (undistorted
    with :meth:`CameraModel.pixel_rays`). Memoised by the camera's geometry
    (size, intrinsics and distortion, not its ``source``; 16 cameras,
    about 10 MB each at 1024 x 768): the stereo backend builds it for a depth
    map's camera, and the products' visibility filter and ortho ask again for
    the same camera (every tile, every view)."""
    return _ray_grid((camera.width, camera.height, float(camera.fx), float(camera.fy), float(camera.cx),
                      float(camera.cy), float(camera.k1), float(camera.k2), float(camera.p1), float(camera.p2),
                      float(camera.k3)))


@functools.lru_cache(maxsize=16)
def _ray_grid(geometry: tuple[Any, ...]) -> np.ndarray:
    camera = CameraModel(*geometry)
    h, w = camera.height, camera.width
    uv = np.empty((h, w, 2))
    uv[..., 0] = np.arange(w)[None, :]
    uv[..., 1] = np.arange(h)[:, None]
    rays = np.empty((h, w, 3), np.float32)
    rays[..., :2] = camera.pixel_rays(uv.reshape(-1, 2))[:, :2].reshape(h, w, 2)
    rays[..., 2] = 1.0
    rays.setflags(write=False)
    return rays


@dataclass(frozen=True)
class Pose:
    """Camera pose: world-to-camera rotation ``R`` (3x3) and centre ``C`` (3,), metres."""

    R: np.ndarray
    C: np.ndarray

    @property
    def t(self) -> np.ndarray:
        """World-to-camera translation ``-R C``."""
        return -self.R @ self.C

    @property
    def optical_axis(self) -> np.ndarray:
        """Unit viewing direction in the world frame."""
        return self.R[2].copy()

    def to_dict(self) -> dict[str, Any]:
        return {"R": np.asarray(self.R).tolist(), "C": np.asarray(self.C).tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pose:
        return cls(R=np.asarray(d["R"], dtype=float), C=np.asarray(d["C"], dtype=float))


# --------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Attitude:
    """Yaw (heading, clockwise from north), pitch and roll in degrees."""

    yaw: float
    pitch: float
    roll: float


@dataclass(frozen=True)
class GnssFix:
    """A GNSS position: WGS84 latitude/longitude (degrees), altitude (metres).

    ``altitude`` is as recorded (EXIF: above sea level for most drones; the
    pipeline never assumes it is above ground). ``source`` is ``"exif"`` or
    ``"csv"``. ``yaw`` (degrees) is an optional heading from a GNSS CSV.
    """

    lat: float
    lon: float
    altitude: float | None
    source: str = "exif"
    yaw: float | None = None


@dataclass
class Frame:
    """One image of the stream with everything read from its file.

    ``index`` is the position in the stream (0-based). ``position`` is the GNSS
    fix in the local world frame (metres), filled in by the runner once the
    project's CRS is known; ``None`` without GNSS.
    """

    path: Path
    name: str
    width: int
    height: int
    capture_time: datetime | None = None
    make: str | None = None
    model: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    gnss: GnssFix | None = None
    relative_altitude: float | None = None
    gimbal: Attitude | None = None
    flight: Attitude | None = None
    camera: CameraModel | None = None
    index: int = -1
    position: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def heading(self) -> float | None:
        """Best heading of the camera's top edge from metadata (degrees), if any."""
        if self.gimbal is not None:
            return self.gimbal.yaw
        if self.gnss is not None and self.gnss.yaw is not None:
            return self.gnss.yaw
        if self.flight is not None:
            return self.flight.yaw
        return None

    def summary(self) -> dict[str, Any]:
        """JSON-ready description (for logs and GeoJSON properties)."""
        return {
            "index": self.index,
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "capture_time": self.capture_time.isoformat() if self.capture_time else None,
            "make": self.make,
            "model": self.model,
            "focal_mm": self.focal_mm,
            "focal_35mm": self.focal_35mm,
            "lat": self.gnss.lat if self.gnss else None,
            "lon": self.gnss.lon if self.gnss else None,
            "altitude": self.gnss.altitude if self.gnss else None,
            "gnss_source": self.gnss.source if self.gnss else None,
            "relative_altitude": self.relative_altitude,
            "heading": self.heading,
        }


# --------------------------------------------------------------------------
# Project frame
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class LocalFrame:
    """The project's metric frame: a projected CRS and a local origin.

    World coordinates used inside the pipeline are ``crs_coords - origin``
    (metres). ``georeferenced`` is false for runs without GNSS, whose products
    are in an arbitrary local frame (``crs`` is then ``None``); ``metric`` says
    whether the scale is metric (GNSS, or a user flight height).
    """

    crs: str | None
    origin: np.ndarray
    georeferenced: bool = True
    metric: bool = True

    def to_crs(self, local: np.ndarray) -> np.ndarray:
        """Local world coordinates (N, 3) to CRS coordinates (float64)."""
        return np.asarray(local, dtype=float) + self.origin

    def to_local(self, crs_xyz: np.ndarray) -> np.ndarray:
        """CRS coordinates (N, 3) to local world coordinates."""
        return np.asarray(crs_xyz, dtype=float) - self.origin

    def to_dict(self) -> dict[str, Any]:
        return {
            "crs": self.crs,
            "origin": np.asarray(self.origin).tolist(),
            "georeferenced": self.georeferenced,
            "metric": self.metric,
        }


# --------------------------------------------------------------------------
# Clusters and bundle adjustment
# --------------------------------------------------------------------------
@dataclass
class Cluster:
    """A closed cluster of consecutive frames and its bundle-adjustment window.

    ``frames`` are stream indices in order; ``window`` is the BA window
    (the middle frame ``frames[len // 2]`` and its two neighbours, fewer for
    clusters of one or two frames); ``middle`` is the frame that gets a depth
    map. ``footprints`` holds the ground polygons (shapely, world metres)
    used to decide the cluster, keyed by frame index; ``reason`` says why the
    cluster closed (``"overlap"``, ``"turn"``, ``"triple"``, ``"max_frames"``, ``"end"``, or
    ``"pause"`` when a live stream paused; a merged strip tail gives ``"overlap+turn"`` etc.).
    """

    id: int
    frames: list[int]
    window: list[int]
    middle: int
    reason: str = "overlap"
    footprints: dict[int, Any] = field(default_factory=dict)
    overlaps: dict[int, float] = field(default_factory=dict)


@dataclass
class Features:
    """Keypoints and descriptors of one frame.

    ``keypoints`` are (N, 2) pixel coordinates in the *full-resolution*
    frame (distorted, as observed), ``descriptors`` (N, D), ``scales`` the
    keypoint size in full-resolution pixels, ``colors`` (N, 3) uint8 RGB.
    """

    frame: int
    keypoints: np.ndarray
    descriptors: np.ndarray
    scales: np.ndarray
    colors: np.ndarray | None = None
    binary: bool = False


@dataclass
class Anchors:
    """Sparse metric guidance for the depth model in one frame.

    ``uv`` (N, 2) pixels in the frame's full-resolution image, ``depth`` (N,)
    z-depth in metres along the optical axis, ``sigma`` (N,) one-sigma depth
    uncertainty in metres, ``points`` (N, 3) the world points (local frame).
    """

    frame: int
    uv: np.ndarray
    depth: np.ndarray
    sigma: np.ndarray
    points: np.ndarray

    def __len__(self) -> int:
        return len(self.depth)

    def scaled(self, scale: float) -> Anchors:
        """Anchors for the image resized by ``scale`` (depth unchanged)."""
        return dataclasses.replace(self, uv=(self.uv + 0.5) * scale - 0.5)

    def sparse_map(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Rasterise to (depth, sigma) maps of ``height`` x ``width``, NaN elsewhere.

        When two anchors fall in one pixel the more certain one wins.
        """
        depth = np.full((height, width), np.nan, dtype=np.float32)
        sigma = np.full((height, width), np.nan, dtype=np.float32)
        if len(self) == 0:
            return depth, sigma
        u = np.round(self.uv[:, 0]).astype(int)
        v = np.round(self.uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        order = np.argsort(-self.sigma[ok])  # least certain first, overwritten later
        uu, vv = u[ok][order], v[ok][order]
        depth[vv, uu] = self.depth[ok][order]
        sigma[vv, uu] = self.sigma[ok][order]
        return depth, sigma


@dataclass
class BAStats:
    """Statistics of one bundle-adjustment window (pixels, seconds)."""

    backend: str
    converged: bool
    iterations: int = 0
    rmse_initial: float = float("nan")
    rmse_final: float = float("nan")
    n_points: int = 0
    n_observations: int = 0
    seconds: float = 0.0
    status: str = "ok"
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class WindowResult:
    """Outcome of a cluster's bundle adjustment.

    ``poses`` maps frame index to its pose (world frame) for every frame of
    the window; ``localized`` the poses of the cluster's other frames, found by
    PnP on the window's tie-points (not bundle-adjusted); ``fixed`` lists the pose anchors that were held fixed;
    ``points`` (N, 3) the triangulated tie-points; ``anchors`` the sparse depth
    of the middle frame, ``frame_anchors`` that of every posed frame of the
    cluster (the middle's included); ``fallback`` is true when the window
    failed and the poses come from GNSS/metadata alone.
    """

    cluster: int
    poses: dict[int, Pose]
    stats: BAStats
    points: np.ndarray
    point_colors: np.ndarray | None = None
    residuals: np.ndarray | None = None
    anchors: Anchors | None = None
    fixed: list[int] = field(default_factory=list)
    fallback: bool = False
    camera: CameraModel | None = None
    localized: dict[int, Pose] = field(default_factory=dict)
    frame_anchors: dict[int, Anchors] = field(default_factory=dict)


# --------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------
@dataclass
class View:
    """An image with its camera and pose, at processing resolution."""

    frame: int
    image: np.ndarray  # (H, W, 3) uint8 RGB
    camera: CameraModel
    pose: Pose


@dataclass
class DepthRequest:
    """Input of a depth model for one cluster.

    ``reference`` is the middle frame, ``neighbours`` its BA neighbours (for
    multi-view backends), all resized to ``camera.width`` (the processing
    width). ``anchors`` are scaled to that resolution. ``device`` is
    ``"cpu"`` or ``"cuda"``; ``seed`` makes stochastic backends repeatable.

    ``min_views``: a multi-view backend may leave unknown (NaN) what fewer
    than this many neighbours confirm, when at least that many neighbours
    were usable. The core asks for 2 when every neighbour comes before the
    reference in the stream (a live window): what only one of them sees
    (mostly the leading part of the image) two partners of a later frame see
    again. Single-view backends ignore it.
    """

    cluster: int
    reference: View
    neighbours: list[View]
    anchors: Anchors
    device: str = "cpu"
    seed: int = 0
    min_views: int = 1


@dataclass
class DepthMap:
    """Dense metric z-depth of one frame.

    ``depth`` (H, W) float32 metres along the optical axis, NaN where unknown;
    ``confidence`` (H, W) float32 in [0, 1]; ``camera`` the intrinsics at this
    resolution (distortion as in the frame: depth pixels are in the frame's own,
    distorted, pixel grid); ``pose`` the frame's pose; ``image`` (H, W, 3) uint8
    RGB at the same resolution, for colouring fused products.
    """

    frame: int
    depth: np.ndarray
    confidence: np.ndarray
    camera: CameraModel
    pose: Pose
    image: np.ndarray | None = None
    cluster: int = -1
    backend: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def valid_fraction(self) -> float:
        return float(np.isfinite(self.depth).mean())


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
