"""The running georeference of a flight: the similarity model frame -> project frame.

Bundle adjustment chains windows through fixed pose anchors, so the
reconstruction ("model frame") is internally consistent; its scale, rotation
and offset are best fixed from all GNSS fixes together plus the cameras'
gravity direction (:func:`~zedmap_gis.georef.similarity.estimate_similarity`).
:class:`Georeferencer` collects one observation per posed frame as windows are
solved and keeps the current estimate, which the next windows use to map GNSS
fixes and gravity into the model frame.
"""

from __future__ import annotations

import numpy as np

from ..config.sections import BundleConfig
from ..model import Frame, Pose
from .priors import prior_axis
from .similarity import ControlObservation, GeorefObservation, Similarity, estimate_similarity


class Georeferencer:
    """Observations of the posed frames and the current similarity (``world = s R model + t``).

    ``sigma_xy`` / ``sigma_z``: GNSS sigmas (metres); ``gimbal_sigma_deg`` /
    ``nadir_sigma_deg``: trust in the attitude prior with and without a gimbal.
    """

    def __init__(self, sigma_xy: float = 2.0, sigma_z: float = 3.0,
                 gimbal_sigma_deg: float = 0.5, nadir_sigma_deg: float = 3.0) -> None:
        self.sigma_xy = sigma_xy
        self.sigma_z = sigma_z
        self.gimbal_sigma_deg = gimbal_sigma_deg
        self.nadir_sigma_deg = nadir_sigma_deg
        self.observations: dict[int, GeorefObservation] = {}
        self.similarity = Similarity()
        self.stats: dict = {}

    @classmethod
    def from_config(cls, bundle: BundleConfig) -> Georeferencer:
        """From the ``[bundle]`` section (its GNSS and attitude sigmas)."""
        return cls(bundle.gnss_sigma_xy, bundle.gnss_sigma_z, bundle.gimbal_sigma_deg, bundle.nadir_sigma_deg)

    def axis_prior(self, frame: Frame) -> tuple[np.ndarray, float]:
        """The frame's expected optical axis (world frame) and sigma (radians)."""
        return prior_axis(frame, self.gimbal_sigma_deg, self.nadir_sigma_deg)

    def axis_prior_model(self, frame: Frame) -> tuple[np.ndarray, float]:
        """The expected optical axis mapped into the model frame, and its sigma (radians)."""
        a, s_a = self.axis_prior(frame)
        return self.similarity.R.T @ a, s_a

    def gnss_in_model(self, frame: Frame) -> np.ndarray | None:
        """The frame's GNSS position mapped into the model frame (metres), or ``None``."""
        if frame.position is None:
            return None
        return self.similarity.inverse_apply(frame.position[None])[0]

    def observe(self, frame: Frame, pose: Pose) -> None:
        """Record a posed frame's link to the project frame (GNSS fix, gravity prior)."""
        a, s_a = self.axis_prior(frame)
        self.observations[frame.index] = GeorefObservation(
            center_model=pose.C.copy(),
            gnss_world=frame.position.copy() if frame.position is not None else None,
            axis_model=pose.R[2].copy(),
            axis_prior=a,
            axis_sigma=s_a,
        )

    def update(self) -> None:
        """Re-estimate the similarity from every observation (needs three GNSS fixes)."""
        obs = list(self.observations.values())
        if sum(o.gnss_world is not None for o in obs) < 3:
            return
        sim, stats = estimate_similarity(obs, self.sigma_xy, self.sigma_z)
        if stats.get("status") == "ok":
            self.similarity = sim
            self.stats = stats

    def final(
        self, control: list[ControlObservation] | None = None, control_k: float = 4.0
    ) -> tuple[Similarity, dict]:
        """The final similarity from every observation, and from ground ``control`` points when
        given (identity without GNSS, unless three or more control points are given)."""
        obs = list(self.observations.values())
        if sum(o.gnss_world is not None for o in obs) < 2 and len(control or []) < 3:
            return Similarity(), {"status": "no GNSS: local frame"}
        return estimate_similarity(obs, self.sigma_xy, self.sigma_z, control=control, control_k=control_k)
