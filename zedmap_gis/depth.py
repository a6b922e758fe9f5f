"""Depth requests for the depth-model stage, and depth maps on disk.

The middle frame of a cluster and its BA neighbours are loaded at the
processing width with the refined camera scaled to match; the middle frame's
anchors are scaled to the same pixel grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import ZedmapError
from .frames import load_rgb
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


def build_request(
    cluster: Cluster,
    result: WindowResult,
    frames: dict[int, Frame],
    width: int,
    device: str = "cpu",
    seed: int = 0,
) -> DepthRequest:
    """The depth request of a cluster: middle frame, neighbours, anchors at ``width`` px."""
    camera = result.camera or frames[cluster.middle].camera
    if camera is None:
        raise ZedmapError(f"cluster {cluster.id}: no camera for the middle frame")
    if cluster.middle not in result.poses:
        raise ZedmapError(f"cluster {cluster.id}: the middle frame has no pose")
    ref = make_view(frames[cluster.middle], camera, result.poses[cluster.middle], width)
    others = [f for f in cluster.window if f != cluster.middle and f in result.poses]
    if len(others) < 2:
        others += [f for f in result.fixed if f in result.poses and f not in others]
    neighbours = [make_view(frames[f], camera, result.poses[f], width) for f in others]
    anchors = result.anchors
    if anchors is None:
        from .model import Anchors

        anchors = Anchors(cluster.middle, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
    scaled = anchors.scaled(ref.camera.width / camera.width)
    return DepthRequest(
        cluster=cluster.id, reference=ref, neighbours=neighbours, anchors=scaled,
        device=device, seed=seed,
    )


def save_depth(path: Path, depth: DepthMap) -> None:
    """Write a depth map (+ camera, pose, image) as ``.npz``, atomically.

    Uncompressed: zlib on a 1024 px depth map and image costs about a second,
    more than the depth map takes to compute; these are work files.
    """
    tmp = path.with_name(path.stem + ".tmp.npz")
    cam = depth.camera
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
    tmp.replace(path)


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
