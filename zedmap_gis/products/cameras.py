"""Per-frame status, georeferenced poses and ground footprints of the cameras.

Status of a frame (``cameras.geojson``):

* ``"anchor"``: adjusted in a bundle-adjustment window, then held fixed as a
  pose anchor of a later window;
* ``"window"``: adjusted in a window (never an anchor), or the frame a window without
  GNSS held fixed to set its gauge;
* ``"fallback"``: its window failed; the pose comes from GNSS/metadata only;
* ``"localized"``: in a cluster but outside its bundle-adjustment window;
  posed by PnP on the window's tie-points (``bundle.localize_members``);
* ``"member"``: in a cluster but in no window, and not localized (no pose of its own);
* ``"unused"``: in no cluster.

Poses are returned in the local project frame (metres), footprints as
shapely polygons in the local frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from shapely.geometry import Polygon

from ..georef import Similarity
from ..model import CameraModel, Cluster, Frame, Pose, WindowResult


def frame_status(frames: dict[int, Frame], windows: list[WindowResult], clusters: list[Cluster]) -> dict[int, str]:
    """Status of every frame (see the module docstring)."""
    adjusted: set[int] = set()
    anchors: set[int] = set()
    fallback: set[int] = set()
    localized: set[int] = set()
    for w in windows:
        if w.fallback:
            fallback.update(w.poses)
            continue
        anchors.update(w.fixed)
        adjusted.update(i for i in w.poses if i not in w.fixed)
        localized.update(w.localized)
    members = {i for c in clusters for i in c.frames}
    status = {}
    for i in frames:
        if i in anchors and i in adjusted:
            status[i] = "anchor"
        elif i in adjusted or i in anchors:  # held fixed only: the gauge frame of a window without GNSS
            status[i] = "window"
        elif i in localized:
            status[i] = "localized"
        elif i in fallback:
            status[i] = "fallback"
        elif i in members:
            status[i] = "member"
        else:
            status[i] = "unused"
    return status


def local_poses(windows: list[WindowResult], georef: Similarity, fallback_poses: bool = True) -> dict[int, Pose]:
    """Each frame's pose in the local frame: from the latest window that adjusted it.

    A pose held fixed in a later window is the same pose. A cluster member
    outside the windows gets its PnP pose on the window's tie-points
    (``WindowResult.localized``); fallback (GNSS-only) poses are used only for
    frames that neither (never with ``fallback_poses=False``). With the identity
    ``georef`` the poses stay in the model frame.
    """
    poses: dict[int, Pose] = {}
    fallback: dict[int, Pose] = {}
    localized: dict[int, Pose] = {}
    for w in windows:
        if not w.fallback:
            localized.update(w.localized)
        for i, pose in w.poses.items():
            if w.fallback:
                fallback[i] = pose
            elif i not in w.fixed or i not in poses:
                poses[i] = pose
    for i, pose in localized.items():
        poses.setdefault(i, pose)
    if fallback_poses:
        for i, pose in fallback.items():
            poses.setdefault(i, pose)
    return {i: georef.apply_pose(p) for i, p in poses.items()}


def window_cameras(frames: dict[int, Frame], windows: list[WindowResult]) -> dict[int, CameraModel]:
    """Each frame's full-resolution camera: from the latest successful window that
    adjusted it (refined intrinsics), else the frame's own camera."""
    cams: dict[int, CameraModel] = {i: f.camera for i, f in frames.items() if f.camera is not None}
    from_window: set[int] = set()
    for w in windows:  # in cluster order: the latest window that adjusted a frame wins
        if w.fallback or w.camera is None:
            continue
        for i in w.poses:
            if i in w.fixed and i in from_window:
                continue  # held fixed here: its pose (and camera) come from an earlier window
            cam = w.camera
            f = frames.get(i)
            if f is not None and cam.width != f.width:
                cam = cam.scaled_to_width(f.width)
            cams[i] = cam
            from_window.add(i)
    return cams


def pose_footprint(pose: Pose, camera: CameraModel, ground_z: float, max_range: float = 1e4) -> Polygon | None:
    """Polygon where the image border's rays (local frame) meet the plane ``z = ground_z``.

    ``None`` when a border ray misses the plane (camera looking above the
    horizon, or below the plane) or meets it beyond ``max_range`` metres.
    """
    rays_cam = camera.pixel_rays(camera.border_pixels(4))
    rays = rays_cam @ np.asarray(pose.R)  # camera -> world directions
    C = np.asarray(pose.C, dtype=float)
    dz = rays[:, 2]
    if np.any(dz >= -1e-9) or C[2] <= ground_z:
        return None
    t = (ground_z - C[2]) / dz
    if np.any(t * np.linalg.norm(rays, axis=1) > max_range):
        return None
    pts = C[None, :2] + t[:, None] * rays[:, :2]
    poly = Polygon(pts)
    if not poly.is_valid or poly.is_empty:
        poly = poly.buffer(0)
    return poly if isinstance(poly, Polygon) and not poly.is_empty else None


def footprints(
    frames: dict[int, Frame],
    poses: dict[int, Pose],
    clusters: list[Cluster],
    ground_z: float | None,
) -> tuple[dict[int, Polygon], dict[str, int]]:
    """Footprint per frame (local frame): from its pose on the ground plane, else its cluster's.

    Cluster footprints come from GNSS positions before georeferencing, so
    they are used only for frames without a pose. Returns the polygons and a
    count per source.
    """
    out: dict[int, Polygon] = {}
    src = {"pose": 0, "cluster": 0}
    cluster_fp: dict[int, Any] = {}
    for c in clusters:
        cluster_fp.update(c.footprints)
    for i, frame in frames.items():
        fp = None
        if i in poses and ground_z is not None and frame.camera is not None:
            fp = pose_footprint(poses[i], frame.camera, ground_z)
            if fp is not None:
                src["pose"] += 1
        if fp is None and isinstance(cluster_fp.get(i), Polygon):
            fp = cluster_fp[i]
            src["cluster"] += 1
        if fp is not None:
            out[i] = fp
    return out, src
