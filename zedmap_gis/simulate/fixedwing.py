"""A fixed-wing flight: serpentine strips joined by banked turns, the camera fixed to the airframe.

The track is a chain of straight lines and circular arcs (CRS metres, horizontal):
strips of equal length along ``heading_deg``, ``(1 - side_overlap)`` of the
footprint apart, joined by U-turns at the radius of a coordinated turn at
``bank_deg`` (``v^2 / (g tan bank)``): a quarter circle, a straight and a
quarter circle where the strips are at least two radii apart, else a bulb (a
turn away, more than a half circle, a turn away again). Frames are taken every
forward spacing along the whole track, in the turns too, as a senseFly
Swinglet CAM does; the strips' length follows from the number of frames.

The airframe's heading is the track's direction, its pitch ``body_pitch_deg``
and its roll that of the coordinated turn, ``atan(v^2 / (g r))``, reached at a
finite roll rate (the commanded roll box-filtered over the distance flown in
``bank / ROLL_RATE_DPS`` seconds); the attitude and position jitter come on
top. The camera looks out of the belly with the image top towards the nose,
so its attitude is the airframe's: no gimbal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np

from ..errors import ZedmapError
from ..geometry import rotation_from_ypr, ypr_from_rotation
from ..model import CameraModel
from .flight import FrameState, clipped_normal, wrap180
from .params import SimParams

#: Standard gravity (m/s^2).
G = 9.80665
#: Roll rate of the airframe entering and leaving a turn (degrees per second).
ROLL_RATE_DPS = 60.0


@dataclass
class Segment:
    """A piece of the track: ``length`` m at signed curvature ``kappa`` (1/m, positive turns
    right, 0 straight), starting at ``s0`` m along the track at ``xy`` with compass heading
    ``psi`` (radians clockwise from grid north)."""

    s0: float
    length: float
    kappa: float
    xy: np.ndarray
    psi: float
    phase: str
    strip: int

    def at(self, u: float) -> tuple[np.ndarray, float]:
        """Position and heading ``u`` m into the segment."""
        if self.kappa == 0.0:
            return self.xy + u * np.array([math.sin(self.psi), math.cos(self.psi)]), self.psi
        psi1 = self.psi + self.kappa * u
        d = np.array([math.cos(self.psi) - math.cos(psi1), math.sin(psi1) - math.sin(self.psi)])
        return self.xy + d / self.kappa, psi1


@dataclass
class Track:
    """The whole track: its segments in order and the speed flown along it (m/s)."""

    segments: list[Segment]
    speed: float

    @property
    def length(self) -> float:
        last = self.segments[-1]
        return last.s0 + last.length

    def segment(self, s: float) -> Segment:
        for seg in self.segments:
            if s < seg.s0 + seg.length:
                return seg
        return self.segments[-1]

    def at(self, s: float) -> tuple[np.ndarray, float, Segment]:
        """Position (CRS m), heading (radians) and segment ``s`` m along the track."""
        seg = self.segment(s)
        xy, psi = seg.at(min(max(s - seg.s0, 0.0), seg.length))
        return xy, psi, seg

    def commanded_roll(self, seg: Segment) -> float:
        """Roll of a coordinated turn along a segment (degrees, positive right wing down)."""
        return math.degrees(math.atan(self.speed**2 * seg.kappa / G))

    def roll(self, s: float, window: float) -> float:
        """The airframe's roll ``s`` m along the track: the commanded roll averaged over
        ``window`` m around ``s`` (level flight before and after the track)."""
        if window <= 0.0:
            return self.commanded_roll(self.segment(s))
        a, b = s - window / 2.0, s + window / 2.0
        total = 0.0
        for seg in self.segments:
            lo, hi = max(a, seg.s0), min(b, seg.s0 + seg.length)
            if hi > lo and seg.kappa != 0.0:
                total += (hi - lo) * self.commanded_roll(seg)
        return total / window


def turn_radius(p: SimParams) -> float:
    """Radius (m) of a coordinated turn at ``speed_mps`` and ``bank_deg``."""
    return p.speed_mps**2 / (G * math.tan(math.radians(p.bank_deg)))


def u_turn(d: float, r: float, sign: float) -> list[tuple[float, float]]:
    """(curvature, length) pieces of a U-turn to a parallel line ``d`` m to the side (right
    for ``sign`` +1, left for -1) at radius ``r`` m."""
    k = sign / r
    if d >= 2.0 * r:
        pieces = [(k, 0.5 * math.pi * r), (0.0, d - 2.0 * r), (k, 0.5 * math.pi * r)]
    else:  # a bulb: away by alpha, towards by pi + 2 alpha, away by alpha
        alpha = math.acos((0.5 * d + r) / (2.0 * r))
        pieces = [(-k, alpha * r), (k, (math.pi + 2.0 * alpha) * r), (-k, alpha * r)]
    return [(kk, length) for kk, length in pieces if length > 1e-9]


def spacings(p: SimParams) -> tuple[float, float]:
    """Forward spacing of the frames and distance between the strips (m, flat ground)."""
    f = p.focal_px
    return ((1.0 - p.forward_overlap) * p.altitude_m * p.height / f,
            (1.0 - p.side_overlap) * p.altitude_m * p.width / f)


def strip_length(p: SimParams) -> float:
    """Length (m) of each strip: the frames' track less the turns, shared by the strips."""
    da, dc = spacings(p)
    turn = sum(length for _k, length in u_turn(dc, turn_radius(p), 1.0))
    return ((p.frames - 1) * da - (p.strips - 1) * turn) / p.strips


def check_fixed_wing(p: SimParams) -> None:
    """Raise :class:`ZedmapError` when the frames cannot fill the strips and their turns."""
    if p.strips < 2:
        return
    da, dc = spacings(p)
    turn = sum(length for _k, length in u_turn(dc, turn_radius(p), 1.0))
    if strip_length(p) < da:
        need = int(math.ceil((p.strips * da + (p.strips - 1) * turn) / da)) + 1
        raise ZedmapError(
            f"simulate: {p.frames} frames are too few for {p.strips} fixed-wing strips: each turn "
            f"takes {turn:.0f} m at {da:.1f} m per frame; use at least {need} frames or fewer strips"
        )


def make_track(p: SimParams, centre_xy: tuple[float, float]) -> Track:
    """The track of the strips and turns, centred on ``centre_xy`` (CRS m)."""
    _da, dc = spacings(p)
    length = max(strip_length(p), 0.0)
    h = math.radians(p.heading_deg)
    fwd = np.array([math.sin(h), math.cos(h)])
    right = np.array([math.cos(h), -math.sin(h)])
    xy = np.asarray(centre_xy, dtype=float) - 0.5 * length * fwd - 0.5 * (p.strips - 1) * dc * right
    psi = h
    r = turn_radius(p)
    segments: list[Segment] = []
    s = 0.0
    for i in range(p.strips):
        pieces = [(0.0, length, "strip")]
        if i < p.strips - 1:
            pieces += [(k, lg, "turn") for k, lg in u_turn(dc, r, 1.0 if i % 2 == 0 else -1.0)]
        for kappa, lg, phase in pieces:
            seg = Segment(s, lg, kappa, xy, psi, phase, i)
            segments.append(seg)
            xy, psi = seg.at(lg)
            s += lg
    return Track(segments, float(p.speed_mps))


def airframe_rotation(heading_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World-to-camera rotation of a camera fixed to an airframe with this heading (degrees
    clockwise from grid north), nose-up pitch and right-wing-down roll: the optical axis out
    of the belly, the image top towards the nose (level flight: a nadir view)."""
    psi, th, ph = (math.radians(a) for a in (heading_deg, pitch_deg, roll_deg))
    f0 = np.array([math.sin(psi), math.cos(psi), 0.0])
    r0 = np.array([math.cos(psi), -math.sin(psi), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    f1 = math.cos(th) * f0 + math.sin(th) * up
    d1 = -math.cos(th) * up + math.sin(th) * f0
    r2 = math.cos(ph) * r0 + math.sin(ph) * d1
    d2 = math.cos(ph) * d1 - math.sin(ph) * r0
    return np.vstack([r2, -f1, d2])


def plan_fixed_wing(
    params: SimParams, camera: CameraModel, centre_xy: tuple[float, float],
    rng: np.random.Generator,
) -> list[FrameState]:
    """The frames of a fixed-wing flight centred on ``centre_xy`` (CRS m), with the true
    (jittered) states; ``C[2]`` is the height above the take-off ground (see
    :func:`~zedmap_gis.simulate.flight.plan_flight`)."""
    del camera  # the spacings follow from the parameters (the camera is made from them)
    p = params
    track = make_track(p, centre_xy)
    da, _dc = spacings(p)
    window = p.speed_mps * p.bank_deg / ROLL_RATE_DPS
    t0 = datetime.fromisoformat(p.start_time)
    sr, sp, sy = p.attitude_jitter_deg
    sh, sv = p.position_jitter_m

    frames: list[FrameState] = []
    for k in range(p.frames):
        s = min(k * da, track.length)
        xy, psi, seg = track.at(s)
        C = np.array([xy[0] + clipped_normal(rng, sh), xy[1] + clipped_normal(rng, sh),
                      p.altitude_m + clipped_normal(rng, sv)])
        heading = wrap180(math.degrees(psi) + clipped_normal(rng, sy))
        pitch = p.body_pitch_deg + clipped_normal(rng, sp)
        roll = track.roll(s, window) + clipped_normal(rng, sr)
        yaw_c, pitch_c, roll_c = ypr_from_rotation(airframe_rotation(heading, pitch, roll))
        yaw_c = wrap180(yaw_c)
        frames.append(
            FrameState(
                index=k,
                name=f"{p.name_prefix}{k + 1:04d}.JPG",
                strip=seg.strip,
                C=C,
                yaw=yaw_c,
                pitch=pitch_c,
                roll=roll_c,
                R=rotation_from_ypr(yaw_c, pitch_c, roll_c),
                time=t0 + timedelta(seconds=round(s / p.speed_mps, 6)),
                velocity=p.speed_mps * np.array([math.sin(psi), math.cos(psi), 0.0]),
                phase=seg.phase,
                body=(heading, float(pitch), float(roll)),
            )
        )
    return frames
