"""``tsdf``: incremental TSDF fusion of metric depth maps with Open3D's VoxelBlockGrid.

Frames and units
----------------
Everything here is in the **model frame** (the reconstruction's frame, metres
up to the georeferencing similarity, see :mod:`zedmap_gis.georef`): depth maps
carry model-frame poses, the voxel grid lives in the model frame and the
returned clouds are model-frame points (float64). Products map them to the
local project frame later.

Depth maps arrive in their frame's own *distorted* pixel grid. Each one is
resampled (nearest neighbour, so no depth is ever interpolated across an
edge) onto a pinhole grid with the same focal lengths, large enough to hold
the whole undistorted image, and then integrated with Open3D's pinhole
intrinsics. Low-confidence and out-of-range pixels are dropped.

Memory
------
Open3D's hash map grows with the mapped area. For long flights, blocks that
none of the last ``release_after`` depth maps touched (the drone has moved
on), and blocks whose centre lies more than ``release_distance`` metres
(horizontally) from the newest camera, are extracted and erased from the
hash map, so the live grid stays bounded by a few footprints whatever the
flight's length or number of strips. The extracted points go to a
:class:`~zedmap_gis.model.CloudChunks` store, on disk under the run's
``work/fusion`` (in memory for a fuser made without a run context), so they
do not accumulate in memory either; :meth:`TSDFFuser.finalize` returns that
store with the live grid's points as its last chunk. A
surface re-observed after its blocks were released (e.g. by a later strip)
is fused again from the new views only, beside the released points.

Open3D's legacy ``ScalableTSDFVolume`` of open3d-cpu 0.20 extracts no points,
hence the tensor ``VoxelBlockGrid``.
"""

from __future__ import annotations

import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from zedmap_gis.model import CameraModel, CloudChunks, DepthMap, PointCloud
from zedmap_gis.stages import FuserParams


@dataclass
class TSDFParams(FuserParams):
    """Parameters of the ``tsdf`` fuser (lengths in model-frame metres).

    ``voxel_size`` 0 = ``voxel_gsd_factor`` x the ground sampling distance of
    the first depth map (its median depth / fx, metres per pixel);
    ``sdf_trunc`` the truncation distance (0 = ``trunc_voxels`` voxels);
    ``weight_threshold``: a voxel is extracted when its accumulated weight is
    *above* it; each depth map adds 1, so 0.5 keeps surfaces seen by one map
    (raise it to ask for more views where many maps overlap);
    ``min_confidence`` pixels below this confidence are ignored;
    ``depth_min`` / ``depth_max`` the depth range used (metres; ``depth_max``
    0 = 4 x the median depth of each map); ``block_resolution`` voxels per
    block side; ``block_count`` the least hash-map capacity in blocks, and
    ``capacity_maps`` the capacity in first-depth-map's worth of blocks (the
    grid is allocated once, when the first map's blocks are known; it still
    grows when needed, but growing rehashes the whole map); ``release_distance`` metres: blocks farther than this
    horizontally from the newest camera are extracted and freed (0 = auto:
    ``release_depths`` x the first map's median depth, about five footprint
    widths; negative = never); ``release_after`` maps: blocks untouched by the
    last this many integrated maps are extracted and freed (0 = never);
    ``release_batch`` release only once at least this many blocks, and at
    least ``release_share`` of the live ones, are due (releases are batched);
    ``release_copy_blocks`` released blocks are copied out (with their
    neighbours) and extracted this many at a time (bounds the copy's memory,
    about 6 kB per block); ``compact_voxels`` stores the voxels' weight and
    colour as uint16 instead of float32 (12 instead of 20 bytes per voxel: the
    grid's memory falls by 40 %; the same fused points, colours within
    rounding); ``device``
    Open3D's device string. ``visibility_filter`` asks the products stage to
    keep only fused points that a depth map supports (within
    ``support_tolerance`` x ``sdf_trunc``) and that no depth map sees through
    (by more than ``free_space_tolerance`` x ``sdf_trunc``), and with
    ``refine="samples"`` to output, for each kept point, the depth samples
    that support it (``"sample"``: the best one only; ``"none"``: the fused
    points themselves), see
    :mod:`zedmap_gis.products.visibility`: it removes the TSDF's bevels behind
    roof edges and its voxel-lattice overhang at edges. Why the defaults:
    ``docs/tuning.md#fuser-tsdf``.
    """

    voxel_gsd_factor: float = 1.5
    sdf_trunc: float = 0.0
    trunc_voxels: float = 3.0
    weight_threshold: float = 0.5
    min_confidence: float = 0.3
    depth_min: float = 0.0
    depth_max: float = 0.0
    block_resolution: int = 8
    block_count: int = 8000
    capacity_maps: float = 6.0
    release_distance: float = 0.0
    release_depths: float = 8.0
    release_after: int = 4
    release_batch: int = 256
    release_share: float = 0.4
    release_copy_blocks: int = 4096
    compact_voxels: bool = True
    device: str = "CPU:0"
    visibility_filter: bool = True
    support_tolerance: float = 0.35
    free_space_tolerance: float = 0.7
    refine: str = "samples"

    def __post_init__(self) -> None:
        if self.voxel_size < 0 or self.voxel_gsd_factor <= 0:
            raise ValueError("voxel_size must be >= 0 and voxel_gsd_factor > 0")
        if self.sdf_trunc < 0 or self.trunc_voxels <= 0:
            raise ValueError("sdf_trunc must be >= 0 and trunc_voxels > 0")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError("min_confidence must be between 0 and 1")
        if self.block_resolution < 2 or self.block_count < 1 or self.capacity_maps <= 0:
            raise ValueError("block_resolution must be >= 2, block_count >= 1 and capacity_maps > 0")
        if not 0.0 <= self.release_share < 1.0:
            raise ValueError("release_share must be in [0, 1)")
        if self.release_copy_blocks < 1:
            raise ValueError("release_copy_blocks must be >= 1")
        if self.release_depths <= 0 or self.release_batch < 1 or self.release_after < 0:
            raise ValueError("release_depths must be > 0, release_batch >= 1 and release_after >= 0")
        if self.refine not in ("samples", "sample", "none"):
            raise ValueError(f"refine must be samples, sample or none, not {self.refine!r}")
        if self.support_tolerance <= 0 or self.free_space_tolerance <= 0:
            raise ValueError("support_tolerance and free_space_tolerance must be > 0")


def depth_map_gsd(depth: DepthMap) -> float:
    """Ground sampling distance of a depth map: median valid depth / fx (metres per pixel)."""
    d = depth.depth[np.isfinite(depth.depth) & (depth.depth > 0)]
    if d.size == 0:
        return float("nan")
    return float(np.median(d)) / float(depth.camera.fx)


@dataclass
class _PinholeGrid:
    """A distorted camera's undistortion onto a pinhole grid (same focal lengths)."""

    K: np.ndarray
    width: int
    height: int
    map_x: np.ndarray | None
    map_y: np.ndarray | None


def pinhole_grid(camera: CameraModel, max_growth: float = 1.25) -> _PinholeGrid:
    """Pinhole grid holding the whole undistorted image of ``camera`` (pixels).

    The output keeps ``fx, fy`` and grows (by at most ``max_growth`` per side)
    to contain the undistorted border of the distorted image. ``map_x/map_y``
    give, for each pinhole pixel, the distorted source pixel (``None`` without
    distortion: the grid is the camera's own).
    """
    if not camera.has_distortion:
        return _PinholeGrid(camera.K, camera.width, camera.height, None, None)
    w, h = camera.width, camera.height
    t = np.linspace(0.0, 1.0, 64)
    border = np.concatenate([
        np.column_stack([t * (w - 1), np.zeros_like(t)]),
        np.column_stack([t * (w - 1), np.full_like(t, h - 1)]),
        np.column_stack([np.zeros_like(t), t * (h - 1)]),
        np.column_stack([np.full_like(t, w - 1), t * (h - 1)]),
    ])
    rays = camera.pixel_rays(border)
    u = camera.fx * rays[:, 0] + camera.cx
    v = camera.fy * rays[:, 1] + camera.cy
    lim_u = (w - 1) * (max_growth - 1.0) / 2.0
    lim_v = (h - 1) * (max_growth - 1.0) / 2.0
    u0 = max(min(0.0, float(np.floor(u.min()))), -lim_u)
    v0 = max(min(0.0, float(np.floor(v.min()))), -lim_v)
    u1 = min(max(w - 1.0, float(np.ceil(u.max()))), w - 1 + lim_u)
    v1 = min(max(h - 1.0, float(np.ceil(v.max()))), h - 1 + lim_v)
    out_w, out_h = int(u1 - u0) + 1, int(v1 - v0) + 1
    K_new = np.array([[camera.fx, 0.0, camera.cx - u0], [0.0, camera.fy, camera.cy - v0], [0.0, 0.0, 1.0]])
    map_x, map_y = cv2.initUndistortRectifyMap(
        camera.K, camera.dist, None, K_new, (out_w, out_h), cv2.CV_32FC1
    )
    return _PinholeGrid(K_new, out_w, out_h, map_x, map_y)


class TSDFFuser:
    """Incremental TSDF fusion (protocol :class:`zedmap_gis.stages.Fuser`).

    :meth:`integrate` fuses one depth map (model frame); :meth:`snapshot`
    and :meth:`finalize` return the fused surface as a model-frame
    :class:`~zedmap_gis.model.CloudChunks` (float64 metres, RGB uint8, unit normals) whose
    ``info`` holds the fusion statistics. Thread-safe (one lock).
    """

    def __init__(self, params: TSDFParams | FuserParams, context: Any = None) -> None:
        import open3d as o3d
        import open3d.core as o3c

        if not isinstance(params, TSDFParams):
            params = TSDFParams(voxel_size=params.voxel_size)
        self.params = params
        self._o3d, self._o3c = o3d, o3c
        self._device = o3c.Device(params.device)
        self._log = getattr(context, "log", None) or (lambda event, **fields: None)
        self._lock = threading.RLock()
        self._vbg: Any = None
        self._sized = False
        self.voxel_size: float | None = None
        self.gsd_first: float | None = None
        self.release_distance: float | None = None  # metres; None = never
        self._grids: dict[tuple[Any, ...], _PinholeGrid] = {}
        out_dir = getattr(context, "out_dir", None)
        self._released = CloudChunks(Path(out_dir) / "work" / "fusion" if out_dir is not None else None)
        self._final: weakref.ref[CloudChunks] | None = None
        self._touched: dict[int, int] = {}  # packed block key -> index of the last map touching it
        self._released_points = 0
        self._released_blocks = 0
        self._releases = 0
        self._peak_blocks = 0
        self._maps = 0
        self._skipped: list[dict[str, Any]] = []
        self._seconds = 0.0
        self._per_map: list[dict[str, Any]] = []

    # ------------------------------------------------------------------
    @property
    def block_size(self) -> float:
        """Side of one voxel block (metres, model frame)."""
        assert self.voxel_size is not None
        return self.voxel_size * self.params.block_resolution

    @property
    def trunc_multiplier(self) -> float:
        assert self.voxel_size is not None
        if self.params.sdf_trunc > 0:
            return self.params.sdf_trunc / self.voxel_size
        return self.params.trunc_voxels

    def _ensure_grid(self, depth: DepthMap) -> None:
        if self._vbg is not None:
            return
        gsd = depth_map_gsd(depth)
        self.gsd_first = gsd
        if self.params.release_distance > 0:
            self.release_distance = float(self.params.release_distance)
        elif self.params.release_distance == 0 and np.isfinite(gsd):
            self.release_distance = float(self.params.release_depths * gsd * depth.camera.fx)
        if self.params.voxel_size > 0:
            self.voxel_size = float(self.params.voxel_size)
        else:
            if not np.isfinite(gsd) or gsd <= 0:
                raise ValueError("cannot derive the voxel size: the first depth map has no valid depth")
            self.voxel_size = float(self.params.voxel_gsd_factor * gsd)
        self._vbg = self._new_grid(1024)  # a probe: sized once the first map's blocks are known
        self._log("fusion_grid", voxel_size=self.voxel_size, gsd=gsd,
                  sdf_trunc=self.voxel_size * self.trunc_multiplier,
                  block_resolution=self.params.block_resolution)

    def _new_grid(self, capacity: int) -> Any:
        o3c = self._o3c
        # Open3D integrates into float32 or uint16 weights and colours (its two kernels);
        # uint16 takes 12 bytes per voxel instead of 20 for the same surfaces.
        small = o3c.uint16 if self.params.compact_voxels else o3c.float32
        return self._o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, small, small),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel_size,
            block_resolution=int(self.params.block_resolution),
            block_count=int(capacity),
            device=self._device,
        )

    def _size_grid(self, first_blocks: int) -> None:
        """Allocate the grid once, for ``capacity_maps`` maps' worth of blocks (at least
        ``block_count``): Open3D's hash map grows by rehashing, which costs seconds, and with
        releases the live grid stays within a few maps."""
        capacity = max(int(self.params.block_count), int(np.ceil(self.params.capacity_maps * first_blocks)))
        self._vbg = self._new_grid(capacity)
        self._sized = True
        self._log("fusion_capacity", blocks=capacity, first_map_blocks=first_blocks)

    def _grid_for(self, camera: CameraModel) -> _PinholeGrid:
        key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, *camera.dist.tolist())
        grid = self._grids.get(key)
        if grid is None:
            grid = pinhole_grid(camera)
            self._grids[key] = grid
        return grid

    def _prepare(self, dm: DepthMap) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Depth (float32 metres, 0 = unknown) and colour (float32 0..1) on the pinhole grid."""
        depth = np.asarray(dm.depth, dtype=np.float32)
        conf = np.asarray(dm.confidence, dtype=np.float32) if dm.confidence is not None else None
        ok = np.isfinite(depth) & (depth > max(self.params.depth_min, 0.0))
        if conf is not None and conf.shape == depth.shape:
            ok &= np.nan_to_num(conf, nan=0.0) >= self.params.min_confidence
        if self.params.depth_max > 0:
            dmax = float(self.params.depth_max)
        else:
            dmax = 4.0 * float(np.median(depth[ok])) if ok.any() else 1.0
        ok &= depth < dmax
        depth = np.where(ok, depth, 0.0).astype(np.float32)
        if dm.image is not None and dm.image.shape[:2] == depth.shape:
            color = np.ascontiguousarray(dm.image[..., :3], dtype=np.uint8)
        else:
            color = np.full((*depth.shape, 3), 128, np.uint8)
        grid = self._grid_for(dm.camera)
        if grid.map_x is not None:
            depth = cv2.remap(depth, grid.map_x, grid.map_y, cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            color = cv2.remap(color, grid.map_x, grid.map_y, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
        color_f = (color.astype(np.float32) / 255.0).astype(np.float32)
        return np.ascontiguousarray(depth), np.ascontiguousarray(color_f), grid.K, dmax

    # ------------------------------------------------------------------
    def integrate(self, depth: DepthMap) -> None:
        """Fuse one depth map (model frame; pixels in its frame's distorted grid)."""
        with self._lock:
            if self._final is not None:
                raise RuntimeError("tsdf: integrate() after finalize()")
            t0 = time.perf_counter()
            if not np.isfinite(depth.depth).any():
                self._skipped.append({"frame": depth.frame, "cluster": depth.cluster, "reason": "no valid depth"})
                self._log("fusion_skipped", level="warning", frame=depth.frame, cluster=depth.cluster,
                          message=f"cluster {depth.cluster}: depth map has no valid pixel, not fused")
                return
            self._ensure_grid(depth)
            d, c, K, dmax = self._prepare(depth)
            used = int((d > 0).sum())
            if used == 0:
                self._skipped.append({"frame": depth.frame, "cluster": depth.cluster,
                                      "reason": "no pixel above the confidence threshold"})
                self._log("fusion_skipped", level="warning", frame=depth.frame, cluster=depth.cluster,
                          message=f"cluster {depth.cluster}: no confident depth, not fused")
                return
            o3c = self._o3c
            R = np.asarray(depth.pose.R, dtype=np.float64)
            C = np.asarray(depth.pose.C, dtype=np.float64)
            E = np.eye(4)
            E[:3, :3] = R
            E[:3, 3] = -R @ C
            intr = o3c.Tensor(np.asarray(K, dtype=np.float64))
            extr = o3c.Tensor(E)
            d_img = self._o3d.t.geometry.Image(o3c.Tensor(d)).to(self._device)
            c_img = self._o3d.t.geometry.Image(o3c.Tensor(c)).to(self._device)
            mult = float(self.trunc_multiplier)
            blocks = self._vbg.compute_unique_block_coordinates(d_img, intr, extr, 1.0, dmax, mult)
            if not self._sized:
                self._size_grid(int(blocks.shape[0]))
            if self.params.release_after > 0:
                touched = self._pack(blocks.cpu().numpy().astype(np.int64).reshape(-1, 3))
                self._touched.update(dict.fromkeys(touched.tolist(), self._maps + 1))
            # Release before the hash map would have to grow (a rehash doubles it). Open3D
            # grows when size + keys asked for exceeds the capacity, counting keys already
            # present, and the keys are asked for twice (clearing new blocks, integrating).
            if self.active_blocks + 2 * int(blocks.shape[0]) > int(self._vbg.hashmap().capacity()):
                self._release(C, force=True)
            if self._releases:
                self._clear_new_blocks(blocks)
            self._vbg.integrate(blocks, d_img, c_img, intr, intr, extr, 1.0, dmax, mult)
            self._maps += 1
            active = int(self._vbg.hashmap().size())
            self._peak_blocks = max(self._peak_blocks, active)
            self._release(C)
            dt = time.perf_counter() - t0
            self._seconds += dt
            self._per_map.append({"frame": depth.frame, "cluster": depth.cluster, "pixels": used,
                                  "blocks_touched": int(blocks.shape[0]), "active_blocks": self.active_blocks,
                                  "seconds": round(dt, 4)})

    def _clear_new_blocks(self, blocks: Any) -> None:
        """Zero the voxels of blocks about to be created. Open3D's hash map reuses the buffer
        slots of erased blocks without clearing them, so a block created after a release
        would start from another place's TSDF, weights and colours."""
        o3c = self._o3c
        buf, new = self._vbg.hashmap().activate(blocks)
        if not bool(new.any()):
            return
        idx = buf[new].to(o3c.int64)
        for name in ("tsdf", "weight", "color"):
            attr = self._vbg.attribute(name)
            if attr.device.get_type() == o3c.Device.DeviceType.CPU:
                # A NumPy view of the CPU buffer: NumPy's fancy assignment is about 20 x
                # faster than Open3D's indexed tensor assignment.
                attr.numpy()[idx.numpy()] = 0
                continue
            shape = (int(idx.shape[0]), *[int(x) for x in attr.shape[1:]])
            attr[idx] = o3c.Tensor.zeros(shape, attr.dtype, attr.device)

    @property
    def active_blocks(self) -> int:
        """Blocks currently allocated in the hash map."""
        return 0 if self._vbg is None else int(self._vbg.hashmap().size())

    def _active_keys(self) -> np.ndarray:
        hm = self._vbg.hashmap()
        idx = hm.active_buf_indices()
        return hm.key_tensor()[idx].numpy().astype(np.int64).reshape(-1, 3)

    @staticmethod
    def _pack(keys: np.ndarray) -> np.ndarray:
        k = keys.astype(np.int64) + (1 << 20)
        return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]

    def _release(self, centre: np.ndarray, force: bool = False) -> int:
        """Extract and erase the blocks that are stale (untouched by the last ``release_after``
        maps) or farther than ``release_distance`` (xy, model metres) from ``centre``; unless
        ``force``, only once they are ``release_batch`` blocks and ``release_share`` of the grid."""
        if self.release_distance is None and self.params.release_after <= 0:
            return 0
        keys = self._active_keys()
        if len(keys) == 0:
            return 0
        bs = self.block_size
        far = np.zeros(len(keys), bool)
        if self.release_distance is not None:
            centres = (keys[:, :2].astype(np.float64) + 0.5) * bs
            far |= np.hypot(centres[:, 0] - centre[0], centres[:, 1] - centre[1]) > self.release_distance
        packed = self._pack(keys)
        if self.params.release_after > 0:
            last = np.fromiter((self._touched.get(k, 0) for k in packed.tolist()), np.int64, len(packed))
            far |= last <= self._maps - self.params.release_after
        n_far = int(far.sum())
        # Release in batches: each one copies the far blocks (and their neighbours) out.
        if n_far == 0 or (not force and n_far < max(self.params.release_batch,
                                                    int(self.params.release_share * len(keys)))):
            return 0
        # In spatial batches (x-major order), each copied out with its neighbours and extracted
        # on its own: the copies stay a few thousand blocks, whatever the release's size.
        far_keys = keys[far]
        far_keys = far_keys[np.lexsort((far_keys[:, 2], far_keys[:, 1], far_keys[:, 0]))]
        step = int(self.params.release_copy_blocks)
        for s in range(0, n_far, step):
            batch = far_keys[s:s + step]
            pts, cols, nrm = self._extract(grid=self._subgrid(keys, packed, batch))
            if len(pts):
                sel = np.isin(self._pack(np.floor(pts / bs).astype(np.int64)), self._pack(batch))
                if sel.any():
                    self._released.append(PointCloud(points=pts[sel], colors=cols[sel], normals=nrm[sel]))
                    self._released_points += int(sel.sum())
            del pts, cols, nrm
        o3c = self._o3c
        self._vbg.hashmap().erase(o3c.Tensor(keys[far].astype(np.int32)).to(self._device))
        for k in packed[far].tolist():
            self._touched.pop(k, None)
        self._released_blocks += n_far
        self._releases += 1
        self._log("fusion_release", blocks=n_far, active_blocks=self.active_blocks,
                  released_points=self._released_points)
        return n_far

    def _subgrid(self, keys: np.ndarray, packed: np.ndarray, wanted: np.ndarray) -> Any:
        """A new grid holding copies of the ``wanted`` blocks (keys (M, 3)) and of their live
        neighbours (26-neighbourhood): extracting it gives the wanted blocks' surface points
        exactly as the whole grid would (the zero crossings, normals and colours of a voxel
        use only its neighbours), at the cost of the blocks copied rather than the whole grid.
        ``keys`` / ``packed``: every live block's key and packed key."""
        o3c = self._o3c
        steps = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
        ring = np.unique(self._pack((wanted[:, None, :] + steps[None]).reshape(-1, 3)))
        take = keys[np.isin(packed, ring)].astype(np.int32)
        hm = self._vbg.hashmap()
        buf, _ = hm.find(o3c.Tensor(take).to(self._device))
        idx = buf.to(o3c.int64)
        grid = self._new_grid(len(take) + 16)
        values = []
        for name in ("tsdf", "weight", "color"):
            attr = self._vbg.attribute(name)
            if attr.device.get_type() == o3c.Device.DeviceType.CPU:
                values.append(o3c.Tensor.from_numpy(attr.numpy()[idx.numpy()]))  # one copy, shared
            else:
                values.append(attr[idx])
        grid.hashmap().insert(o3c.Tensor(take).to(self._device), values)
        return grid

    def _extract(self, per_block: int | None = None, grid: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface points of the live grid (or of ``grid``): (N, 3) float64, (N, 3) uint8, (N, 3) float32.

        ``per_block`` the first guess of points per block (default: one surface
        layer, ``block_resolution`` squared)."""
        grid = self._vbg if grid is None else grid
        blocks = 0 if grid is None else int(grid.hashmap().size())
        if blocks == 0:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32)
        # Open3D sizes its output buffers for every voxel of the blocks unless given an
        # estimate (a GB for 60 000 blocks), and silently truncates at the estimate: start at
        # one surface layer per block and double while the output comes back full.
        if per_block is None:
            per_block = int(self.params.block_resolution) ** 2
        estimate = max(1024, blocks * per_block)
        cap = blocks * int(self.params.block_resolution) ** 3
        while True:
            pcd = grid.extract_point_cloud(float(self.params.weight_threshold), int(estimate))
            n = 0 if pcd.is_empty() else int(pcd.point.positions.shape[0])
            if n < estimate or estimate >= cap:
                break
            estimate = min(cap, estimate * 2)
        if pcd.is_empty():
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32)
        pts = pcd.point.positions.cpu().numpy().astype(np.float64)
        if "colors" in pcd.point:
            cols = np.clip(np.rint(pcd.point.colors.cpu().numpy() * 255.0), 0, 255).astype(np.uint8)
        else:
            cols = np.full((len(pts), 3), 128, np.uint8)
        if "normals" in pcd.point:
            nrm = pcd.point.normals.cpu().numpy().astype(np.float32)
        else:
            nrm = np.zeros((len(pts), 3), np.float32)
        return pts, cols, nrm

    def _cloud(self) -> CloudChunks:
        """The released chunks plus the live grid's points (a last, in-memory chunk)."""
        pts, cols, nrm = self._extract()
        info = self.stats(points=self._released_points + len(pts), live_points=len(pts))
        return self._released.with_chunk(PointCloud(points=pts, colors=cols, normals=nrm), info)

    def stats(self, **extra: Any) -> dict[str, Any]:
        """Fusion statistics (JSON-ready; lengths in model-frame metres)."""
        vs = self.voxel_size
        return {
            "backend": "tsdf",
            "engine": f"open3d {self._o3d.__version__} VoxelBlockGrid",
            "voxel_dtypes": "tsdf float32, weight and colour "
                            + ("uint16" if self.params.compact_voxels else "float32"),
            "voxel_size": vs,
            "gsd_first_map": self.gsd_first,
            "sdf_trunc": vs * self.trunc_multiplier if vs else None,
            "block_resolution": self.params.block_resolution,
            "capacity_blocks": None if self._vbg is None else int(self._vbg.hashmap().capacity()),
            "weight_threshold": self.params.weight_threshold,
            "min_confidence": self.params.min_confidence,
            "maps_integrated": self._maps,
            "maps_skipped": list(self._skipped),
            "active_blocks": self.active_blocks,
            "peak_active_blocks": self._peak_blocks,
            "release_distance": self.release_distance,
            "release_after": self.params.release_after,
            "releases": self._releases,
            "released_blocks": self._released_blocks,
            "released_points": self._released_points,
            "integrate_seconds": round(self._seconds, 3),
            "visibility_filter": (
                {"support_tol": self.params.support_tolerance * vs * self.trunc_multiplier,
                 "free_tol": self.params.free_space_tolerance * vs * self.trunc_multiplier,
                 "refine": self.params.refine}
                if self.params.visibility_filter and vs else None
            ),
            "per_map": list(self._per_map),
            **extra,
        }

    def snapshot(self) -> CloudChunks:
        """The fused surface so far (model frame), for live previews; fusion continues."""
        with self._lock:
            return self._cloud()

    def finalize(self) -> CloudChunks:
        """The final fused cloud (model frame, float64 metres, RGB, normals, ``info``).

        A :class:`~zedmap_gis.model.CloudChunks`: the released chunks (on disk
        under ``work/fusion`` in a run) and the live grid's points. The voxel
        grid is freed; the fuser keeps only a weak reference to the store, so
        that the caller decides when its memory goes. Asking again returns the
        same store while the caller still holds it."""
        with self._lock:
            if self._final is not None:
                cloud = self._final()
                if cloud is None:
                    raise RuntimeError("tsdf: finalize() was called before and its cloud has been released")
                return cloud
            cloud = self._cloud()
            self._final = weakref.ref(cloud)
            self._vbg, self._touched = None, {}
            self._released = CloudChunks(None)  # the files now belong to the returned store
            self._log("fusion_done", points=len(cloud), maps=self._maps,
                      voxel_size=self.voxel_size, peak_active_blocks=self._peak_blocks,
                      released_blocks=self._released_blocks, chunks=cloud.chunk_count)
            return cloud
