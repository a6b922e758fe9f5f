"""The flight: camera model, serpentine plan, true attitudes and the noisy reports.

Poses follow :mod:`zedmap_gis.geometry`: ``R`` world-to-camera, ``C`` the
camera centre in the CRS (easting, northing, up; metres), attitudes as
(yaw, pitch, roll) of :func:`rotation_from_ypr` (pitch -90 = nadir, yaw = the
heading of the image top). The camera faces the direction of flight, so the
yaw flips by 180 degrees on every other strip, as a DJI mission flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta

import numpy as np

from ..geometry import rotation_from_ypr
from ..model import CameraModel
from .params import SimParams


@dataclass
class FrameState:
    """Truth and reports of one frame.

    ``C`` (3,) true camera centre (CRS m; until :func:`finalize_flight`, its z
    is the height above the take-off ground); ``yaw, pitch, roll`` the true
    attitude (degrees; the pitch is jittered around -90 and may pass it, a tilt
    beyond nadir, where :func:`rotation_from_ypr` is continuous) and ``R`` its
    world-to-camera rotation; ``velocity``
    (3,) m/s; ``gnss`` (3,) the reported (noisy) position in CRS metres or
    ``None``; ``gimbal`` the reported (yaw, pitch, roll) of the gimbal,
    ``flight`` those of the aircraft body (degrees); ``relative_altitude`` the
    true height of the camera above the take-off ground (m); ``phase``
    ``"strip"`` or ``"turn"`` (a fixed-wing's frames between strips ``strip`` and
    ``strip + 1``); ``body`` the true (heading, pitch, roll) of a fixed-wing's
    airframe, to which the camera is fixed (degrees; ``None`` for a multirotor).
    """

    index: int
    name: str
    strip: int
    C: np.ndarray
    yaw: float
    pitch: float
    roll: float
    R: np.ndarray
    time: datetime
    velocity: np.ndarray
    gnss: np.ndarray | None = None
    gimbal: tuple[float, float, float] = (0.0, -90.0, 0.0)
    flight: tuple[float, float, float] = (0.0, 0.0, 0.0)
    relative_altitude: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)
    phase: str = "strip"
    body: tuple[float, float, float] | None = None


def make_camera(params: SimParams) -> CameraModel:
    """The true camera: square pixels, focal length from the 35 mm equivalent, Brown distortion."""
    p = params
    f = p.focal_px
    k1, k2, p1, p2, k3 = (float(v) for v in p.distortion)
    return CameraModel(
        width=int(p.width),
        height=int(p.height),
        fx=f,
        fy=f,
        cx=(p.width - 1) / 2.0 + float(p.principal_offset_px[0]),
        cy=(p.height - 1) / 2.0 + float(p.principal_offset_px[1]),
        k1=k1,
        k2=k2,
        p1=p1,
        p2=p2,
        k3=k3,
        source="simulator",
        guessed=False,
    )


def clipped_normal(rng: np.random.Generator, sigma: float) -> float:
    """A normal deviate of ``sigma`` clipped at 3 sigma (the simulator's pose jitter)."""
    return float(np.clip(rng.normal(0.0, 1.0), -3.0, 3.0) * sigma)


def wrap180(a: float) -> float:
    """Angle in degrees wrapped to (-180, 180]."""
    a = math.fmod(a + 180.0, 360.0)
    if a <= 0.0:
        a += 360.0
    return a - 180.0


def plan_flight(
    params: SimParams, camera: CameraModel, centre_xy: tuple[float, float],
    rng: np.random.Generator,
) -> list[FrameState]:
    """Serpentine plan centred on ``centre_xy`` (CRS m) with the true (jittered) states.

    Strips run along ``heading_deg``; strip ``i`` is offset to the right of
    the first. Consecutive frames are ``(1 - forward_overlap)`` of the
    along-track footprint apart, strips ``(1 - side_overlap)`` of the
    cross-track footprint (flat ground at the take-off elevation).
    ``C[2]`` is the height above the take-off ground until
    :func:`finalize_flight` adds its elevation.
    """
    p = params
    A = p.altitude_m
    along = A * camera.height / camera.fy
    across = A * camera.width / camera.fx
    da = (1.0 - p.forward_overlap) * along
    dc = (1.0 - p.side_overlap) * across
    h = math.radians(p.heading_deg)
    fwd = np.array([math.sin(h), math.cos(h), 0.0])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    per = [p.frames // p.strips + (1 if i < p.frames % p.strips else 0) for i in range(p.strips)]
    t0 = datetime.fromisoformat(p.start_time)
    sr, sp, sy = p.attitude_jitter_deg
    sh, sv = p.position_jitter_m

    def jitter(sigma: float) -> float:
        return clipped_normal(rng, sigma)

    frames: list[FrameState] = []
    t = 0.0
    idx = 0
    for i, n in enumerate(per):
        off = (i - (p.strips - 1) / 2.0) * dc
        direction = 1.0 if i % 2 == 0 else -1.0
        yaw_plan = p.heading_deg if direction > 0 else p.heading_deg + 180.0
        if i > 0:
            t += p.strip_turn_s
        for j in range(n):
            s = (j - (n - 1) / 2.0) * da * direction
            C = np.array([centre_xy[0], centre_xy[1], 0.0]) + s * fwd + off * right
            C[0] += jitter(sh)
            C[1] += jitter(sh)
            C[2] = A + jitter(sv)
            yaw = wrap180(yaw_plan + jitter(sy))
            pitch = -90.0 + jitter(sp)
            roll = jitter(sr)
            frames.append(
                FrameState(
                    index=idx,
                    name=f"{p.name_prefix}{idx + 1:04d}.JPG",
                    strip=i,
                    C=C,
                    yaw=yaw,
                    pitch=pitch,
                    roll=roll,
                    R=rotation_from_ypr(yaw, pitch, roll),
                    time=t0 + timedelta(seconds=round(t, 6)),
                    velocity=fwd * direction * da / p.frame_interval_s,
                )
            )
            idx += 1
            if j < n - 1:
                t += p.frame_interval_s
        t += p.frame_interval_s
    return frames


def border_rays(camera: CameraModel, samples: int = 16) -> np.ndarray:
    """Camera-frame rays (z = 1) through points along the image border (N, 3)."""
    w, h = camera.width - 1.0, camera.height - 1.0
    s = np.linspace(0.0, 1.0, samples)
    uv = np.concatenate(
        [
            np.column_stack([s * w, np.zeros_like(s)]),
            np.column_stack([s * w, np.full_like(s, h)]),
            np.column_stack([np.zeros_like(s), s * h]),
            np.column_stack([np.full_like(s, w), s * h]),
        ]
    )
    return camera.pixel_rays(uv)


def footprint_bounds(
    frames: list[FrameState], camera: CameraModel, drop: float, view_limit_deg: float | None = None
) -> tuple[float, float, float, float]:
    """Bounding box (CRS m) of the frames' footprints on a plane ``drop`` m below the take-off
    ground (``C[2]`` being heights above the take-off ground). With ``view_limit_deg``, rays
    further off nadir are taken at that angle (banked frames see beyond the box)."""
    rays = border_rays(camera)
    pts = []
    for f in frames:
        d = rays @ f.R  # rows: R^T r
        if view_limit_deg is not None:
            horiz = np.hypot(d[:, 0], d[:, 1])
            cap = np.tan(np.radians(view_limit_deg))
            steep = np.maximum(-d[:, 2], horiz / cap)  # the descent at the limit, or the ray's own
            d = np.column_stack([d[:, :2], -steep])
        d = d[d[:, 2] < -1e-6]
        s = (-drop - f.C[2]) / d[:, 2]
        pts.append(f.C[None, :2] + s[:, None] * d[:, :2])
        pts.append(f.C[None, :2])
    allp = np.concatenate(pts)
    return (
        float(allp[:, 0].min()),
        float(allp[:, 1].min()),
        float(allp[:, 0].max()),
        float(allp[:, 1].max()),
    )


def finalize_flight(
    frames: list[FrameState], takeoff_z: float, params: SimParams, rng: np.random.Generator
) -> None:
    """Make ``C`` absolute (take-off ground elevation ``takeoff_z``) and draw the reports:
    GNSS fixes (noise and bias; none without GNSS), gimbal angles (IMU noise), body attitude
    (a fixed-wing's: its true airframe attitude with the IMU noise; the camera has no gimbal,
    its "gimbal" angles are the camera's attitude with that noise)."""
    p = params
    sh, sv = p.gnss_sigma_m
    bias = np.asarray(p.gnss_bias_m, dtype=float)
    for f in frames:
        f.relative_altitude = float(f.C[2])
        f.C = np.array([f.C[0], f.C[1], takeoff_z + f.C[2]])
        noise = np.array([rng.normal(0, sh), rng.normal(0, sh), rng.normal(0, sv)])
        imu = rng.normal(0.0, p.imu_sigma_deg, 3)
        body = np.array([rng.normal(0, 1.0), rng.normal(-2.0, 1.0), rng.normal(0, 1.5)])
        f.gnss = (f.C + bias + noise) if p.gnss else None
        f.gimbal = (
            wrap180(f.yaw + imu[0]),
            float(f.pitch + imu[1]),
            float(f.roll + imu[2]),
        )
        if f.body is not None:
            bh, bp, br = f.body
            f.flight = (wrap180(bh + imu[0]), float(bp + imu[1]), float(br + imu[2]))
            continue
        heading = math.degrees(math.atan2(f.velocity[0], f.velocity[1]))
        f.flight = (wrap180(heading + body[0]), float(body[1]), float(body[2]))


def inner_box(
    frames: list[FrameState], camera: CameraModel, altitude: float
) -> tuple[float, float, float, float]:
    """Box (CRS m) of the frame centres grown by a quarter of the smaller footprint side."""
    c = np.array([f.C[:2] for f in frames])
    grow = 0.25 * altitude * min(camera.width / camera.fx, camera.height / camera.fy)
    return (
        float(c[:, 0].min() - grow),
        float(c[:, 1].min() - grow),
        float(c[:, 0].max() + grow),
        float(c[:, 1].max() + grow),
    )
