"""Poses of a cluster's frames outside its BA window, by PnP on the window's tie-points.

Each member is matched against the nearest window frame; its keypoints matched
to map points of that frame give 2D-3D correspondences (model frame, metres)
for a RANSAC PnP and a refinement on the inliers. Members are not added to the
map (the BA window stays the paper's three frames); their poses give every
frame a refined camera and add their GNSS fixes to the georeference.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from ..model import CameraModel, Cluster, Frame, Pose
from ..stages import Matcher
from .chain import Chain


def localize_members(
    cluster: Cluster,
    frames: dict[int, Frame],
    camera: CameraModel,
    poses: dict[int, Pose],
    chain: Chain,
    matcher: Matcher,
    member_width: int,
    log: Callable[..., None],
) -> dict[int, Pose]:
    """Poses (model frame, world-to-camera) of the members of ``cluster`` not in ``poses``.

    ``camera`` is the window's full-resolution camera; members are matched at
    most ``member_width`` pixels wide (0 = the window frames' width). A member
    that cannot be posed is logged ``member_unlocalized`` and left out.
    """
    store = chain.store
    out: dict[int, Pose] = {}
    ids = [f for f in cluster.frames if f not in poses]
    for f in ids:
        ref = min((w for w in cluster.window if w in chain.kp_pid), key=lambda w: abs(w - f), default=None)
        if ref is None:
            continue
        try:
            fm = store.get(frames[f], max_width=member_width or None)
            fr = store.get(frames[ref])
            matches = matcher.match(fm, fr)
        except Exception as exc:
            log("member_unlocalized", frame=f, reason=str(exc))
            continue
        lut = chain.kp_pid[ref]
        if len(matches) == 0:
            continue
        pid = lut[np.clip(matches[:, 1], 0, len(lut) - 1)]
        ok = (pid >= 0) & (matches[:, 1] < len(lut))
        if ok.sum() < 20:
            log("member_unlocalized", frame=f, reason=f"{int(ok.sum())} 2D-3D matches")
            continue
        obj = chain.map_xyz[pid[ok]]
        img = camera.pixel_rays(fm.keypoints[matches[ok, 0]])[:, :2]
        thr = 2.0 / (camera.fx * store.scale_of(f))  # 2 pixels at the member's matching resolution
        good, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, np.eye(3), None, reprojectionError=thr, iterationsCount=300,
            confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
        )
        if not good or inl is None or len(inl) < 15:
            log("member_unlocalized", frame=f, reason="PnP failed")
            continue
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], np.eye(3), None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        out[f] = Pose(R=R, C=(-R.T @ tvec).ravel())
    # Members are not kept in the feature store: no later window needs them.
    for f in ids:
        if f not in chain.kp_pid:
            store.drop(f)
    return out
