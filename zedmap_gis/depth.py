"""Depth requests for the depth-model stage, and depth maps on disk.

The middle frame of a cluster (or, with ``depth.frames``, each of the
window's or the cluster's frames) and its stereo neighbours are loaded at the
processing width with the refined camera scaled to match; the frame's
anchors are scaled to the same pixel grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import ZedmapError
from .frames import load_rgb
from .io.atomic import atomic_path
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


def depth_frames(cluster: Cluster, result: WindowResult, mode: str = "middle") -> list[int]:
    """The frames of ``cluster`` that get a depth map, the middle first.

    ``mode`` (``depth.frames``, :class:`~zedmap_gis.config.DepthConfig`): ``"middle"``;
    ``"window"`` adds the middle's bundle-adjusted neighbours; ``"all"`` every
    other member with a pose (PnP-localized). Frames without a pose are left out.
    """
    out = [cluster.middle]
    if mode in ("window", "all"):
        out += [f for f in cluster.window if f != cluster.middle and f in result.poses]
    if mode == "all":
        out += [f for f in cluster.frames if f not in out and (f in result.poses or f in result.localized)]
    return out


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
) -> DepthRequest:
    """The depth request of one frame of a cluster at ``width`` px: the frame (the middle by
    default), its stereo neighbours and its anchors.

    The middle frame's neighbours are given by :func:`middle_partners`
    (``partners`` of them); another frame's by :func:`_partners`. ``min_views`` comes from
    :func:`min_views`.
    """
    ref_id = cluster.middle if reference is None else reference
    camera = result.camera or frames[ref_id].camera
    if camera is None:
        raise ZedmapError(f"cluster {cluster.id}: no camera for frame {ref_id}")

    def pose_of(f: int) -> Pose | None:
        return result.poses.get(f, result.localized.get(f))

    if pose_of(ref_id) is None:
        what = "the middle frame" if ref_id == cluster.middle else f"frame {ref_id}"
        raise ZedmapError(f"cluster {cluster.id}: {what} has no pose")
    ref = make_view(frames[ref_id], camera, pose_of(ref_id), width)
    if ref_id == cluster.middle:
        others = middle_partners(cluster, result, partners)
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
        device=device, seed=seed, min_views=min_views(ref_id, others),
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
