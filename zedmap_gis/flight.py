"""What the pipeline has learnt about the flight so far, shared by its stages.

Ingestion sets the flight's image size and camera from the first frame;
bundle adjustment writes the ground level, the refined camera and the
camera's yaw relative to the direction of travel; clustering reads heights
above ground and headings. One object instead of callbacks between stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import CameraModel, Frame


@dataclass
class FlightState:
    """The flight's shared state.

    ``flight_height``: a user's height above ground (metres, ``input.flight_height``);
    ``size``: the flight's image size (pixels); ``camera``: the flight camera
    (from EXIF or a camera file, then as refined by each window); ``ground_z``:
    the ground level (local world z, metres); ``heading_offset``: camera yaw
    minus the direction of travel (degrees, a multiple of 90), for frames
    without a heading in their metadata; ``ground_tried``: the two-view ground
    estimate of the first frames was attempted.
    """

    flight_height: float | None = None
    size: tuple[int, int] | None = None
    camera: CameraModel | None = None
    ground_z: float | None = None
    heading_offset: float | None = None
    ground_tried: bool = False

    def metadata_height(self, frame: Frame) -> float | None:
        """Height above ground (metres) from the user or the frame's metadata alone."""
        if self.flight_height is not None:
            return float(self.flight_height)
        if frame.relative_altitude is not None and frame.relative_altitude > 1.0:
            return float(frame.relative_altitude)
        return None

    def height_above_ground(self, frame: Frame) -> float | None:
        """Height above ground of ``frame`` (metres): a user flight height, then DJI's
        relative altitude, then the frame's GNSS height over the estimated ground level."""
        h = self.metadata_height(frame)
        if h is not None:
            return h
        if frame.position is None or self.ground_z is None:
            return None
        h = float(frame.position[2] - self.ground_z)
        return h if h > 1.0 else None

    def needs_ground(self, frame: Frame) -> bool:
        """True while ``frame``'s height above ground needs a ground level nobody has estimated."""
        return (self.metadata_height(frame) is None and frame.position is not None
                and self.ground_z is None and not self.ground_tried)

    def heading(self, frame: Frame, prev: Frame | None, nxt: Frame | None = None) -> float | None:
        """Heading of the camera's image top (degrees clockwise from north, in [0, 360)):
        the metadata's, else the direction of travel (from ``prev`` to ``frame``, or from
        ``frame`` to ``nxt``) plus :attr:`heading_offset`; ``None`` when unknown."""
        if frame.heading is not None:
            return frame.heading
        a, b = (prev, frame) if prev is not None else (frame, nxt)
        if a is None or b is None or a.position is None or b.position is None:
            return None
        d = np.asarray(b.position[:2], float) - np.asarray(a.position[:2], float)
        if np.hypot(*d) < 1e-3:
            return None
        return float(np.degrees(np.arctan2(d[0], d[1])) + (self.heading_offset or 0.0)) % 360.0

    def learn_ground(self, points: np.ndarray) -> None:
        """The ground level from a solved window's tie-points (local world, metres): their
        median height, once there are ten or more."""
        if len(points) >= 10:
            self.ground_z = float(np.median(np.asarray(points)[:, 2]))
