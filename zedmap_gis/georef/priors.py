"""What a frame's attitude metadata says about its camera: the expected optical axis."""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_from_ypr
from ..model import Frame

#: Straight down in the world frame (x east, y north, z up).
NADIR = np.array([0.0, 0.0, -1.0])


def has_mapping_gimbal(frame: Frame) -> bool:
    """True when the frame reports a gimbal pitched down enough to map (below -30 degrees)."""
    return frame.gimbal is not None and frame.gimbal.pitch < -30.0


def prior_axis(
    frame: Frame, gimbal_sigma_deg: float = 0.5, nadir_sigma_deg: float = 3.0
) -> tuple[np.ndarray, float]:
    """Expected optical axis (world frame, unit) and its sigma (radians): the gimbal's if
    reported, else straight down (a mapping flight without attitude metadata)."""
    if has_mapping_gimbal(frame):
        R = rotation_from_ypr(frame.gimbal.yaw, frame.gimbal.pitch, frame.gimbal.roll)
        return R[2].copy(), np.radians(gimbal_sigma_deg)
    return NADIR.copy(), np.radians(nadir_sigma_deg)
