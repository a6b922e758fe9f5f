"""Geometry gates of a solved window: what a small reprojection error cannot show.

A window can reproject its tie-points to a fraction of a pixel and still be
wrong: frames solved onto one point while GNSS has them tens of metres apart
(a collapsed baseline), a scale or position that contradicts GNSS, a camera
looking sideways while its gimbal says straight down. Each check returns the
reason the window is rejected, or ``None``. Distances are compared in metres
of the project frame (model-frame distances times the running georeference's
scale); GNSS contradictions are measured in GNSS sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import BundleConfig
from ..georef import Georeferencer
from ..georef.priors import has_mapping_gimbal
from ..model import Frame, Pose

#: Straight down (world frame, z up).
_DOWN = np.array([0.0, 0.0, -1.0])


def _sigma_norm(d: np.ndarray, sigma_xy: float, sigma_z: float) -> float:
    """The length of a displacement (metres) in GNSS sigmas."""
    return float(np.sqrt((d[0] ** 2 + d[1] ** 2) / sigma_xy**2 + d[2] ** 2 / sigma_z**2))


@dataclass
class GnssAgreement:
    """How well a window's solved centres agree with GNSS, in GNSS sigmas.

    ``baseline``: the worst baseline error of a new frame against another frame
    of the window (``pair``: the two frames and their solved and GNSS distances,
    metres); ``centre``: the median distance of the new frames to their fixes
    through the running georeference (``None`` before it exists).
    """

    baseline: float = 0.0
    pair: tuple[int, int, float, float] | None = None
    centre: float | None = None
    frames: int = 0


def gnss_agreement(
    poses: dict[int, Pose], fixed: set[int], frames: dict[int, Frame], georef: Georeferencer, bundle: BundleConfig,
) -> GnssAgreement:
    """The window's new (not fixed) frames with a GNSS fix against GNSS: each one's baseline
    to every other frame of the window (fixed ones included) against their GNSS baseline, in
    sigmas of the difference of two fixes, and each one's centre against its fix."""
    s = georef.similarity.s
    sig_xy, sig_z = bundle.gnss_sigma_xy, bundle.gnss_sigma_z
    gnss = {f: georef.gnss_in_model(frames[f]) for f in poses}
    new = [f for f in sorted(poses) if f not in fixed and gnss[f] is not None]
    out = GnssAgreement(frames=len(new))
    for i, a in enumerate(new):
        for b in sorted(poses):
            if b == a or gnss[b] is None or (b in new and new.index(b) < i):
                continue
            solved = (poses[a].C - poses[b].C) * s
            measured = (gnss[a] - gnss[b]) * s
            e = _sigma_norm(solved - measured, sig_xy * np.sqrt(2), sig_z * np.sqrt(2))
            if e > out.baseline:
                out.baseline = e
                out.pair = (a, b, float(np.linalg.norm(solved)), float(np.linalg.norm(measured)))
    if new and len(georef.observations) >= 3:
        out.centre = float(np.median([_sigma_norm((poses[f].C - gnss[f]) * s, sig_xy, sig_z) for f in new]))
    return out


def gnss_contradiction(agreement: GnssAgreement, k: float) -> str | None:
    """Why the window contradicts GNSS (``k``: ``bundle.gnss_gate_k``; 0 = off): a baseline off
    by more than ``k`` sigmas (collapsed or mis-scaled), or centres more than ``2 k`` sigmas
    off their fixes (drifted; one fix alone is noisier than a baseline's two)."""
    if k <= 0:
        return None
    if agreement.pair is not None and agreement.baseline > k:
        a, b, ls, lm = agreement.pair
        return (f"frames {a} and {b} solved {ls:.1f} m apart where GNSS has them {lm:.1f} m apart "
                f"({agreement.baseline:.1f} sigmas, limit {k:g})")
    if agreement.centre is not None and agreement.centre > 2 * k:
        return (f"solved centres {agreement.centre:.1f} GNSS sigmas from their fixes "
                f"(median over {agreement.frames} frames, limit {2 * k:g})")
    return None


def implausible_attitude(
    poses: dict[int, Pose], fixed: set[int], frames: dict[int, Frame], georef: Georeferencer, bundle: BundleConfig,
) -> str | None:
    """Whether a new frame's optical axis (through the running georeference) is implausible:
    more than ``bundle.max_gimbal_error_deg`` from its reported gimbal axis, or, without a
    gimbal, tilted more than ``bundle.max_tilt_deg`` from straight down."""
    R_world = georef.similarity.R
    for f in sorted(poses):
        if f in fixed:
            continue
        axis = R_world @ poses[f].R[2]
        frame = frames[f]
        if has_mapping_gimbal(frame) and bundle.max_gimbal_error_deg > 0:
            prior, _ = georef.axis_prior(frame)
            err = float(np.degrees(np.arccos(np.clip(axis @ prior, -1.0, 1.0))))
            if err > bundle.max_gimbal_error_deg:
                return (f"frame {f} looks {err:.0f} degrees away from its gimbal's axis "
                        f"(limit {bundle.max_gimbal_error_deg:g})")
        elif not has_mapping_gimbal(frame) and bundle.max_tilt_deg > 0:
            tilt = tilt_deg(axis)
            if tilt > bundle.max_tilt_deg:
                return f"frame {f} solved {tilt:.0f} degrees from straight down (limit {bundle.max_tilt_deg:g})"
    return None


def tilt_deg(axis_world: np.ndarray) -> float:
    """The angle (degrees) between an optical axis (project frame, unit) and straight down."""
    return float(np.degrees(np.arccos(np.clip(np.asarray(axis_world) @ _DOWN, -1.0, 1.0))))
