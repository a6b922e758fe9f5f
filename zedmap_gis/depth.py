"""Depth requests for the depth-model stage, and depth maps on disk.

The frames of a cluster that get a depth map (``depth.frames``: the middle,
the window's or every posed frame, or by default the middle plus a greedy cover
of the ground two or more frames see, :class:`DepthCover`) and their stereo
neighbours are loaded at the processing width with the refined camera scaled
to match; the frame's anchors are scaled to the same pixel grid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapely import union_all
from shapely.geometry import GeometryCollection
from shapely.geometry.base import BaseGeometry

from .errors import ZedmapError
from .frames import load_rgb
from .io.atomic import atomic_path
from .metrics.coverage import GroundPlane, footprints, multi_view_area
from .model import CameraModel, Cluster, DepthMap, DepthRequest, Frame, Pose, View, WindowResult


def resolve_device(device: str) -> str:
    """``"auto"`` -> ``"cuda"`` when torch sees a GPU, else ``"cpu"``; ``"cuda"`` is checked."""
    if device not in ("auto", "cpu", "cuda") and not device.startswith("cuda:"):
        raise ZedmapError(f"depth device must be auto, cpu or cuda, not {device!r}")
    if device == "cpu":
        return "cpu"
    try:
        import torch

        has_cuda = bool(torch.cuda.is_available())
    except ImportError:
        has_cuda = False
    if device == "auto":
        return "cuda" if has_cuda else "cpu"
    if not has_cuda:
        raise ZedmapError(f"depth device {device!r} requested but no CUDA GPU is available")
    return device


def depth_device(requested: str, devices: tuple[str, ...] = ("cpu", "cuda")) -> str:
    """The device a depth model runs on: ``requested`` (auto, cpu, cuda) for a model that can
    use ``devices``. A CPU-only model given ``"auto"`` gets ``"cpu"`` without torch being
    imported to look for a GPU (about a second of a run on a CPU machine)."""
    if requested == "auto" and "cuda" not in devices:
        return "cpu"
    return resolve_device(requested)


def make_view(frame: Frame, camera: CameraModel, pose: Pose, width: int) -> View:
    """The frame's image at ``width`` pixels with the matching camera."""
    width = min(width, frame.width)
    cam = camera.scaled_to_width(width)
    image = load_rgb(frame.path, width)
    if image.shape[:2] != (cam.height, cam.width):
        cam = camera.scaled(image.shape[1] / camera.width)
    return View(frame=frame.index, image=image, camera=cam, pose=pose)


def depth_frames(cluster: Cluster, result: WindowResult, mode: str = "middle",
                 cover: DepthCover | None = None, usable: Callable[[int], bool] | None = None) -> list[int]:
    """The frames of ``cluster`` that get a depth map, the middle first.

    ``mode`` (``depth.frames``, :class:`~zedmap_gis.config.DepthConfig`): ``"middle"``
    (the paper's); ``"window"`` adds the middle's bundle-adjusted neighbours; ``"all"``
    every other member with a pose (PnP-localized); ``"cover"`` the frames
    :meth:`DepthCover.choose` picks (``cover`` carries what earlier clusters' maps cover;
    a fresh one without) among those ``usable`` accepts (all by default; the caller
    leaves out frames it will not map, e.g. oblique ones, so that the cover maps
    their ground from others). Frames without a pose are left out.
    """
    if mode == "cover":
        return (cover if cover is not None else DepthCover()).choose(cluster, result, usable)
    out = [cluster.middle]
    if mode in ("window", "all"):
        out += [f for f in cluster.window if f != cluster.middle and f in result.poses]
    if mode == "all":
        out += [f for f in cluster.frames if f not in out and (f in result.poses or f in result.localized)]
    return out


@dataclass
class DepthCover:
    """The greedy cover of ``depth.frames = "cover"``, kept across the clusters of a run.

    Per cluster, the middle frame, then the cluster's other posed frames (window
    frames before PnP-posed members; only frames the caller will map, ``usable``),
    each while its map would add at least ``min_gain`` of its footprint's area of
    ground that two or more posed frames (earlier clusters' included) see and no
    map chosen so far covers. The middle keeps its partners (:func:`middle_partners`,
    ``partners`` of them); another frame is paired with the two posed frames, of
    this window or an earlier one, that see most of that ground with it
    (:meth:`pair`), so that ground two strips see is mapped too. A map is taken to
    cover its frame's footprint where a partner sees it. Footprints are cast onto
    the plane at the cluster's median tie-point height (model frame; normal +z
    unless the cameras do not look down along -z, then their mean viewing
    direction reversed, fixed at the first cluster).

    State: ``covered`` the ground mapped (2D plane coordinates, metres);
    ``poses`` / ``footprints`` every posed frame so far; ``chosen`` the partners
    of each chosen non-middle frame, by (cluster, frame), for :func:`build_request`;
    ``mapped`` the frames chosen per cluster.
    """

    min_gain: float = 0.10
    partners: int = 2
    normal: np.ndarray | None = None
    covered: BaseGeometry = field(default_factory=GeometryCollection)
    poses: dict[int, Pose] = field(default_factory=dict)
    footprints: dict[int, BaseGeometry] = field(default_factory=dict)
    chosen: dict[tuple[int, int], list[int]] = field(default_factory=dict)
    mapped: dict[int, list[int]] = field(default_factory=dict)

    #: Baseline over height above the ground of a usable pair, and the largest angle
    #: between the two optical axes (degrees).
    BASE_RATIO = (0.03, 0.8)
    MAX_AXIS_ANGLE = 40.0

    def plane(self, result: WindowResult) -> GroundPlane | None:
        """The cluster's ground plane (model frame), or ``None`` without three tie-points."""
        pts = np.asarray(result.points, dtype=float).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < 3 or not result.poses:
            return None
        if self.normal is None:
            axis = np.mean([np.asarray(p.R)[2] for p in result.poses.values()], axis=0)
            self.normal = np.array([0.0, 0.0, 1.0]) if axis[2] < -0.5 else -axis / np.linalg.norm(axis)
        return GroundPlane.with_normal(self.normal, float(np.median(pts @ self.normal)))

    def pair(self, f: int, pool: list[int], plane: GroundPlane, want: BaseGeometry, default: list[int]) -> list[int]:
        """Two stereo partners for frame ``f``: the frame of ``pool`` whose footprint shares most
        of ``want`` (ground still to map) with ``f``'s, and ``f``'s first ``default`` partner
        (its stream neighbours: a second opinion from a well-placed view); pairs with a baseline
        or axis angle outside :attr:`BASE_RATIO` / :attr:`MAX_AXIS_ANGLE` are left out."""
        C, axis = np.asarray(self.poses[f].C), np.asarray(self.poses[f].R)[2]
        height = float(plane.normal @ C) - plane.height
        lo, hi = self.BASE_RATIO
        cos_max = np.cos(np.radians(self.MAX_AXIS_ANGLE))
        ok = [p for p in pool if p != f and p in self.footprints
              and lo <= np.linalg.norm(np.asarray(self.poses[p].C) - C) / height <= hi
              and float(np.asarray(self.poses[p].R)[2] @ axis) >= cos_max]
        mine = self.footprints[f].intersection(want)
        new = {p: mine.intersection(self.footprints[p]).area for p in ok}
        best = max(new, key=new.__getitem__, default=None)
        out = [best] if best is not None and new[best] > 0 else []
        return out + [p for p in default if p not in out and p in self.poses][: 2 - len(out)]

    def choose(self, cluster: Cluster, result: WindowResult,
               usable: Callable[[int], bool] | None = None) -> list[int]:
        """The frames of ``cluster`` that get a depth map (the middle first, when ``usable``
        accepts it); what their maps cover joins :attr:`covered`. A fallback window (GNSS
        poses) or one without tie-points gets its middle only.

        Called again for the same cluster (after its members were posed by PnP), it returns
        only the frames it adds now, so that the middle's map can start before the members
        are posed."""
        mid = cluster.middle
        ok = usable or (lambda f: True)
        again = cluster.id in self.mapped
        out = list(self.mapped.get(cluster.id, []))
        start = len(out)
        plane = None if result.fallback or result.camera is None else self.plane(result)
        posed = {**result.localized, **result.poses}  # bundle-adjusted poses first
        here = footprints(posed, result.camera, plane) if plane is not None else {}
        mine = [f for f in cluster.frames if f in here]
        if not mine:
            self.mapped[cluster.id] = out if again else [mid] if ok(mid) else []
            return self.mapped[cluster.id][start:]
        self.poses.update(posed)
        self.footprints.update(here)
        region = union_all([here[f] for f in mine])
        near = [f for f, fp in self.footprints.items() if fp.intersects(region)]
        target = multi_view_area([self.footprints[f] for f in near], 2).intersection(region)

        def reach(f: int, partners: list[int]) -> BaseGeometry:
            seen = [self.footprints[p] for p in partners if p in self.footprints]
            if f not in here or not seen:
                return GeometryCollection()
            return here[f].intersection(union_all(seen)).intersection(target)

        chosen = []
        if not again and ok(mid):
            out.append(mid)
            chosen.append(reach(mid, middle_partners(cluster, result, self.partners)))
        covered = union_all([*chosen, self.covered.intersection(region.envelope)])
        window = [f for f in cluster.window if f != mid and f in result.poses and f in here and ok(f)]
        members = [f for f in cluster.frames
                   if f != mid and f not in window and f in result.localized and f in here and ok(f)]
        while True:
            pick = None
            want = target.difference(covered)
            for tier in (window, members):
                pairs = {f: self.pair(f, near, plane, want, _partners(f, cluster, result))
                         for f in tier if f not in out}
                new = {f: reach(f, ps).difference(covered).area for f, ps in pairs.items()}
                best = max(new, key=new.__getitem__, default=None)
                if best is not None and new[best] >= self.min_gain * here[best].area:
                    pick = best
                    break
            if pick is None:
                break
            out.append(pick)
            self.chosen[(cluster.id, pick)] = pairs[pick]
            chosen.append(reach(pick, pairs[pick]))
            covered = covered.union(chosen[-1])
        self.covered = union_all([self.covered, *chosen])
        self.mapped[cluster.id] = out
        return out[start:]


def _partners(ref: int, cluster: Cluster, result: WindowResult) -> list[int]:
    """Stereo partners of a non-middle reference: the nearest posed frames in the stream,
    one before and one after it where there are (bundle-adjusted frames preferred)."""
    adjusted = [f for f in result.poses if f != ref]
    placed = [f for f in result.localized if f != ref and f not in result.poses]
    out: list[int] = []
    for side in (lambda f: f < ref, lambda f: f > ref):
        for pool in (adjusted, placed):
            cands = sorted((f for f in pool if side(f)), key=lambda f: abs(f - ref))
            if cands:
                out.append(cands[0])
                break
    rest = sorted((f for f in adjusted + placed if f not in out), key=lambda f: (f not in result.poses, abs(f - ref)))
    return out + rest[: max(0, 2 - len(out))]


def middle_partners(cluster: Cluster, result: WindowResult, partners: int = 2) -> list[int]:
    """The stereo partners of a cluster's middle frame, at most ``partners``: its
    bundle-adjusted window neighbours, then the cluster's other members with a
    PnP pose, nearest in the stream first, then the pose anchors (fixed frames of
    the earlier windows) nearest in the stream. With the default two, a full window
    gives its two neighbours and a short one is made up by the nearest anchors."""
    mid = cluster.middle

    def nearest(pool: list[int]) -> list[int]:
        return sorted(pool, key=lambda f: (abs(f - mid), f))

    window = nearest([f for f in cluster.window if f != mid and f in result.poses])
    members = nearest([f for f in cluster.frames if f != mid and f not in window and f in result.localized])
    fixed = nearest([f for f in result.fixed if f in result.poses and f not in window and f != mid])
    return (window + members + fixed)[:partners]


def build_request(
    cluster: Cluster,
    result: WindowResult,
    frames: dict[int, Frame],
    width: int,
    device: str = "cpu",
    seed: int = 0,
    reference: int | None = None,
    partners: int = 2,
    cover: DepthCover | None = None,
) -> DepthRequest:
    """The depth request of one frame of a cluster at ``width`` px: the frame (the middle by
    default), its stereo neighbours and its anchors.

    The middle frame's neighbours are given by :func:`middle_partners`
    (``partners`` of them); a frame ``cover`` chose by its :attr:`DepthCover.chosen`
    (posed in this window or an earlier one; every pixel one of them confirms counts);
    another frame's by :func:`_partners`. ``min_views`` comes from :func:`min_views`.
    """
    ref_id = cluster.middle if reference is None else reference
    camera = result.camera or frames[ref_id].camera
    if camera is None:
        raise ZedmapError(f"cluster {cluster.id}: no camera for frame {ref_id}")
    known = cover.poses if cover is not None else {}

    def pose_of(f: int) -> Pose | None:
        return result.poses.get(f, result.localized.get(f, known.get(f)))

    if pose_of(ref_id) is None:
        what = "the middle frame" if ref_id == cluster.middle else f"frame {ref_id}"
        raise ZedmapError(f"cluster {cluster.id}: {what} has no pose")
    ref = make_view(frames[ref_id], camera, pose_of(ref_id), width)
    picked = cover.chosen.get((cluster.id, ref_id)) if cover is not None else None
    if ref_id == cluster.middle:
        others = middle_partners(cluster, result, partners)
    elif picked:
        others = [f for f in picked if pose_of(f) is not None]
    else:
        others = _partners(ref_id, cluster, result)
    neighbours = [make_view(frames[f], camera, pose_of(f), width) for f in others]
    anchors = result.frame_anchors.get(ref_id)
    if anchors is None and ref_id == cluster.middle:
        anchors = result.anchors
    if anchors is None:
        from .model import Anchors

        anchors = Anchors(ref_id, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
    scaled = anchors.scaled(ref.camera.width / camera.width)
    return DepthRequest(
        cluster=cluster.id, reference=ref, neighbours=neighbours, anchors=scaled,
        device=device, seed=seed, min_views=1 if picked else min_views(ref_id, others),
    )


def min_views(reference: int, neighbours: list[int]) -> int:
    """The :attr:`~zedmap_gis.model.DepthRequest.min_views` of a depth request: 2 when the
    reference has at least two stereo neighbours and all of them precede it in the stream
    (a live window's frame against its pose anchors), else 1.

    Such a frame's leading part is seen by one neighbour at most, so its stereo there has
    no second opinion; the next frames' depth maps see that part again
    (docs/tuning.md#depth).
    """
    return 2 if len(neighbours) >= 2 and all(f < reference for f in neighbours) else 1


def save_depth(path: Path, depth: DepthMap) -> None:
    """Write a depth map (+ camera, pose, image) as ``.npz``, atomically.

    Uncompressed: these are work files, and zlib would cost more time than
    the depth map takes to compute.
    """
    cam = depth.camera
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            frame=depth.frame,
            cluster=depth.cluster,
            depth=depth.depth.astype(np.float32),
            confidence=depth.confidence.astype(np.float32),
            camera=np.array([cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy,
                             cam.k1, cam.k2, cam.p1, cam.p2, cam.k3]),
            R=depth.pose.R,
            C=depth.pose.C,
            image=depth.image if depth.image is not None else np.zeros((0, 0, 3), np.uint8),
            backend=np.array(depth.backend),
        )


def load_depth(path: Path) -> DepthMap:
    """Read a depth map written by :func:`save_depth`."""
    with np.load(path, allow_pickle=False) as z:
        c = z["camera"]
        cam = CameraModel(int(c[0]), int(c[1]), *map(float, c[2:11]), source="depth")
        image = z["image"]
        return DepthMap(
            frame=int(z["frame"]),
            cluster=int(z["cluster"]),
            depth=z["depth"],
            confidence=z["confidence"],
            camera=cam,
            pose=Pose(R=z["R"], C=z["C"]),
            image=image if image.size else None,
            backend=str(z["backend"]),
        )
