"""Epipolar rectification of the reference frame against one neighbour, from BA poses.

Frames and grids:

* **original grid**: the frame's own distorted pixels at processing width
  (what :class:`zedmap_gis.model.View` holds and the depth map is returned in);
* **rectified grid**: pixels of two virtual pinhole cameras (no distortion)
  that share a focal length ``f`` and the rotation computed by
  :func:`cv2.stereoRectify`, turned in steps of 90 degrees so that the
  neighbour always lies along the rectified +x axis. The reference is thus
  always the *left* image, whatever the flight direction, and a point at
  rectified z-depth ``z_r`` has the disparity ``u_ref - u_nb = f B / z_r - shift``
  where ``B`` is the baseline (metres) and ``shift`` the principal-point offset
  between the two rectified images (pixels, chosen so that SGM searches from 0).

The geometry (rotations, baseline, focal length) comes first; the rectified
image bounds need the disparity range (see :mod:`.range`) and are set by
:func:`build_grids`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from zedmap_gis.model import CameraModel, View


def border_pixels(camera: CameraModel, step: int = 8) -> np.ndarray:
    """Pixels (N, 2) along the border of ``camera``'s image, every ``step`` pixels."""
    w, h = camera.width - 1.0, camera.height - 1.0
    us = np.append(np.arange(0.0, w, step), w)
    vs = np.append(np.arange(0.0, h, step), h)
    return np.concatenate([
        np.column_stack([us, np.zeros_like(us)]),
        np.column_stack([us, np.full_like(us, h)]),
        np.column_stack([np.zeros_like(vs), vs]),
        np.column_stack([np.full_like(vs, w), vs]),
    ])


@dataclass
class PairGeometry:
    """Rectifying geometry of (reference, neighbour).

    ``R_ref`` / ``R_nb`` rotate the original camera frames into the rectified
    frames (3x3); ``baseline`` is ``|C_nb - C_ref|`` (metres) and lies along the
    rectified +x axis; ``f`` the rectified focal length (pixels);
    ``quarter_turns`` how many 90-degree turns were added to OpenCV's
    rectification (0 to 3; 1 or 3 for a baseline along the image's v axis).
    """

    neighbour: int
    R_ref: np.ndarray
    R_nb: np.ndarray
    baseline: float
    f: float
    quarter_turns: int


def pair_geometry(ref: View, nb: View) -> PairGeometry:
    """Rectifying rotations of a pair from the (BA) poses with :func:`cv2.stereoRectify`.

    Works for a baseline in any direction in the image; raises ``ValueError``
    for a (near) zero baseline.
    """
    R1w, C1 = np.asarray(ref.pose.R, float), np.asarray(ref.pose.C, float)
    R2w, C2 = np.asarray(nb.pose.R, float), np.asarray(nb.pose.C, float)
    baseline = float(np.linalg.norm(C2 - C1))
    if not baseline > 1e-6:
        raise ValueError(f"frames {ref.frame} and {nb.frame} have no baseline")
    R = R2w @ R1w.T  # reference camera -> neighbour camera
    T = (R2w @ (C1 - C2)).reshape(3, 1)
    size = (ref.camera.width, ref.camera.height)
    R1, R2, *_ = cv2.stereoRectify(
        ref.camera.K, ref.camera.dist, nb.camera.K, nb.camera.dist, size, R, T,
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1,
    )
    # Direction of the neighbour's centre in the rectified reference frame: OpenCV
    # aligns it with +-x (horizontal) or +-y (vertical); turn it onto +x.
    b = R1 @ (R1w @ (C2 - C1))
    angle = np.arctan2(b[1], b[0])
    k = int(np.round(angle / (np.pi / 2))) % 4
    a = -k * np.pi / 2
    Q = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    R_ref, R_nb = Q @ R1, Q @ R2
    bb = R_ref @ (R1w @ (C2 - C1)) / baseline
    if bb[0] < 0.99:
        raise ValueError(f"rectification of frames {ref.frame}/{nb.frame} failed (baseline direction {bb})")
    f = float(0.5 * (ref.camera.fx + ref.camera.fy))
    return PairGeometry(nb.frame, R_ref, R_nb, baseline, f, k)


def rectified_normalised(rays: np.ndarray, R_rect: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate rays (N, 3) into a rectified frame; returns (x/z, y/z) (N, 2) and z (N,).

    ``z`` is the rectified z of a ray whose original z is 1, so that for a
    point at original z-depth ``d`` the rectified z-depth is ``d * z``.
    """
    X = np.asarray(rays, dtype=float) @ R_rect.T
    z = X[:, 2]
    return X[:, :2] / z[:, None], z


def _inside(map_x: np.ndarray, map_y: np.ndarray, camera: CameraModel) -> np.ndarray:
    """uint8 mask of the rectified pixels whose source lies inside ``camera``'s image."""
    return (
        (map_x >= 0) & (map_x <= camera.width - 1) & (map_y >= 0) & (map_y <= camera.height - 1)
    ).astype(np.uint8)


@dataclass
class RectifiedPair:
    """Rectified images and grids of one pair.

    ``K_ref`` / ``K_nb`` rectified intrinsics (pixels; they differ only in
    ``cx``: ``K_nb[0, 2] = K_ref[0, 2] + shift``); ``size`` (width, height) of both
    rectified images; ``left`` / ``right`` the rectified grey images (uint8,
    reference = left); ``shift`` the disparity offset (pixels): a measured SGM
    disparity ``d`` means ``f B / z_r = d + shift``; ``num_disp`` the SGM search
    width (pixels, multiple of 16) starting at 0; ``pad`` columns added at the
    left of both images so that SGM returns disparities from the reference's
    first column on; ``u_rect`` / ``v_rect`` (H, W) float32 the rectified position
    of every reference pixel (original grid), ``z_factor`` (H, W) the ratio of
    rectified to original z-depth; ``inside_left`` / ``inside_right`` (H_r, W_r)
    uint8 masks (1 where the rectified pixel comes from inside the original
    image); ``coverage`` the fraction of reference pixels inside the grid.
    """

    geometry: PairGeometry
    K_ref: np.ndarray
    K_nb: np.ndarray
    size: tuple[int, int]
    shift: float
    num_disp: int
    pad: int
    left: np.ndarray
    right: np.ndarray
    u_rect: np.ndarray
    v_rect: np.ndarray
    z_factor: np.ndarray
    inside_left: np.ndarray
    inside_right: np.ndarray
    coverage: float


def build_grids(
    ref: View,
    nb: View,
    geom: PairGeometry,
    d_range: tuple[float, float],
    ref_rays: np.ndarray,
    ref_gray: np.ndarray,
    nb_gray: np.ndarray,
    max_pixels: int = 4_000_000,
) -> RectifiedPair | None:
    """Rectified images of a pair for the disparity range ``d_range`` (pixels, ``f B / z_r``).

    The rectified grid covers the reference pixels that can see the neighbour
    for some disparity in the range (rows shared by both images, columns whose
    match may fall inside the neighbour). Maps come from
    :func:`cv2.initUndistortRectifyMap` with each frame's Brown distortion.
    Returns ``None`` when the two images do not overlap.
    """
    f = geom.f
    d_lo, d_hi = float(d_range[0]), float(d_range[1])
    # Bounds from the image borders (reference: cached normalised coordinates).
    nb_border = nb.camera.pixel_rays(border_pixels(nb.camera))
    xy_nb, _ = rectified_normalised(nb_border, geom.R_nb)
    rb = np.concatenate([ref_rays[[0, -1]].reshape(-1, 2), ref_rays[:, [0, -1]].reshape(-1, 2)]).astype(float)
    xy_rb, _ = rectified_normalised(np.column_stack([rb, np.ones(len(rb))]), geom.R_ref)
    y0 = max(xy_rb[:, 1].min(), xy_nb[:, 1].min())
    y1 = min(xy_rb[:, 1].max(), xy_nb[:, 1].max())
    # A reference pixel at x sees the neighbour at x - d/f, d in [d_lo, d_hi].
    x0 = max(xy_rb[:, 0].min(), xy_nb[:, 0].min() + d_lo / f)
    x1 = min(xy_rb[:, 0].max(), xy_nb[:, 0].max() + d_hi / f)
    if not (y1 - y0) * f > 16 or not (x1 - x0) * f > 16:
        return None
    shift = float(np.floor(d_lo))
    num_disp = int(np.ceil(max(d_hi - shift, 16.0) / 16.0) * 16)
    pad = num_disp
    width = int(np.ceil((x1 - x0) * f)) + 1 + pad
    height = int(np.ceil((y1 - y0) * f)) + 1
    if width * height > max_pixels:
        return None
    cx_ref = -x0 * f + pad
    cy = -y0 * f
    K_ref = np.array([[f, 0.0, cx_ref], [0.0, f, cy], [0.0, 0.0, 1.0]])
    K_nb = K_ref.copy()
    K_nb[0, 2] = cx_ref + shift
    size = (width, height)
    m1x, m1y = cv2.initUndistortRectifyMap(ref.camera.K, ref.camera.dist, geom.R_ref, K_ref, size, cv2.CV_32FC1)
    m2x, m2y = cv2.initUndistortRectifyMap(nb.camera.K, nb.camera.dist, geom.R_nb, K_nb, size, cv2.CV_32FC1)
    left = cv2.remap(ref_gray, m1x, m1y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    right = cv2.remap(nb_gray, m2x, m2y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside_left = _inside(m1x, m1y, ref.camera)
    inside_right = _inside(m2x, m2y, nb.camera)
    # Every reference pixel's rectified position: a homography of its normalised coordinates.
    h_img, w_img = ref_rays.shape[:2]
    uv = cv2.perspectiveTransform(ref_rays.reshape(-1, 1, 2), K_ref @ geom.R_ref).reshape(h_img, w_img, 2)
    u_rect = np.ascontiguousarray(uv[..., 0])
    v_rect = np.ascontiguousarray(uv[..., 1])
    r = geom.R_ref[2].astype(np.float32)
    z_ref = ref_rays[..., 0] * r[0] + ref_rays[..., 1] * r[1] + r[2]
    inside = (u_rect >= pad) & (u_rect <= width - 1) & (v_rect >= 0) & (v_rect <= height - 1)
    return RectifiedPair(
        geometry=geom, K_ref=K_ref, K_nb=K_nb, size=size, shift=shift, num_disp=num_disp, pad=pad,
        left=left, right=right, u_rect=u_rect, v_rect=v_rect, z_factor=z_ref.astype(np.float32),
        inside_left=inside_left, inside_right=inside_right, coverage=float(inside.mean()),
    )


def to_reference(pair: RectifiedPair, disparity: np.ndarray, max_step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Rectified disparity (H_r, W_r, pixels, ``f B / z_r``) to the reference's original grid.

    Returns ``(depth, disp)``: z-depth (H, W) float32 metres along the
    reference's optical axis, NaN where unknown, and the disparity sampled at
    each reference pixel (pixels). Disparity is interpolated bilinearly
    where the four rectified neighbours are valid and differ by less than
    ``max_step`` pixels, else the nearest rectified pixel is taken (no
    blending across depth edges).
    """
    mx, my = pair.u_rect, pair.v_rect
    lin = cv2.remap(disparity, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    near = cv2.remap(disparity, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    use_lin = np.isfinite(lin) & (np.abs(lin - near) < max_step)
    d = np.where(use_lin, lin, near)
    g = pair.geometry
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (g.f * g.baseline) / (d * pair.z_factor)
    depth[~(d > 0.5)] = np.nan
    return depth.astype(np.float32), d.astype(np.float32)
