"""Quality gates that catch what a small reprojection error does not: collapsed or mis-scaled
windows, centres off their GNSS fixes, implausible attitudes, depth maps metres off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.bundle.gates import gnss_agreement, gnss_contradiction, implausible_attitude, tilt_deg
from zedmap_gis.config import BundleConfig
from zedmap_gis.geometry import rotation_from_ypr
from zedmap_gis.georef import Georeferencer, Similarity
from zedmap_gis.model import Anchors, Attitude, CameraModel, DepthMap, Frame, Pose
from zedmap_gis.pipeline.consistency import MapConsistency, anchor_error

NADIR = rotation_from_ypr(0.0, -90.0, 0.0)


def _frames(centres: np.ndarray, gimbal: bool = True) -> dict[int, Frame]:
    out = {}
    for i, c in enumerate(centres):
        f = Frame(path=Path(f"{i}.jpg"), name=f"{i}.jpg", width=100, height=80, index=i)
        f.position = np.asarray(c, dtype=float)
        if gimbal:
            f.gimbal = Attitude(0.0, -90.0, 0.0)
        out[i] = f
    return out


def _strip(n: int = 4, step: float = 25.0) -> np.ndarray:
    return np.array([[0.0, k * step, 100.0] for k in range(n)])


def test_a_window_that_agrees_with_gnss_passes() -> None:
    bundle, georef = BundleConfig(), Georeferencer()
    gnss = _strip()
    rng = np.random.default_rng(0)
    frames = _frames(gnss + rng.normal(0, [2.0, 2.0, 3.0], gnss.shape))  # fixes with the sigmas' noise
    poses = {i: Pose(NADIR, c) for i, c in enumerate(gnss)}
    agreement = gnss_agreement(poses, {0}, frames, georef, bundle)
    assert agreement.frames == 3 and agreement.baseline < 5.0
    assert gnss_contradiction(agreement, bundle.gnss_gate_k) is None
    assert implausible_attitude(poses, {0}, frames, georef, bundle) is None


def test_a_collapsed_window_is_rejected() -> None:
    """Three frames solved onto one point where GNSS has them 25 m apart: the reprojection
    error can be tiny (a pure rotation fits the tie-points), the baselines cannot."""
    bundle, georef = BundleConfig(), Georeferencer()
    frames = _frames(_strip())
    poses = {0: Pose(NADIR, _strip()[0])} | {i: Pose(NADIR, _strip()[1] + 0.1 * i) for i in (1, 2, 3)}
    agreement = gnss_agreement(poses, {0}, frames, georef, bundle)
    reason = gnss_contradiction(agreement, bundle.gnss_gate_k)
    assert reason is not None and "GNSS has them" in reason and "sigmas" in reason
    assert gnss_contradiction(agreement, 0.0) is None  # 0 turns the gate off


def test_a_window_at_twice_the_scale_is_rejected() -> None:
    bundle, georef = BundleConfig(), Georeferencer()
    frames = _frames(_strip())
    poses = {i: Pose(NADIR, 2.0 * c - _strip()[0]) for i, c in enumerate(_strip())}
    assert gnss_contradiction(gnss_agreement(poses, {0}, frames, georef, bundle), 5.0) is not None


def test_centres_that_drifted_off_their_fixes_are_rejected() -> None:
    """The right shape 30 m off, through a running georeference of three or more frames."""
    bundle, georef = BundleConfig(), Georeferencer()
    frames = _frames(_strip())
    for i in range(3):  # the earlier frames were on their fixes
        georef.observe(frames[i], Pose(NADIR, frames[i].position))
    poses = {i: Pose(NADIR, c + np.array([30.0, 0.0, 0.0])) for i, c in enumerate(_strip()) if i >= 2}
    agreement = gnss_agreement(poses, set(), frames, georef, bundle)
    assert agreement.baseline < 1.0 and agreement.centre > 10.0
    assert "from their fixes" in gnss_contradiction(agreement, 5.0)


def test_implausible_attitudes() -> None:
    bundle, georef = BundleConfig(), Georeferencer()
    frames = _frames(_strip(2))
    side = rotation_from_ypr(0.0, -90.0 + 40.0, 0.0)  # 40 degrees off the gimbal's nadir
    reason = implausible_attitude({0: Pose(NADIR, _strip()[0]), 1: Pose(side, _strip()[1])}, {0}, frames,
                                  georef, bundle)
    assert reason is not None and "gimbal" in reason
    # Without a gimbal (a fixed wing banking in a turn) 40 degrees is plausible, 70 is not.
    free = _frames(_strip(2), gimbal=False)
    assert implausible_attitude({1: Pose(side, _strip()[1])}, set(), free, georef, bundle) is None
    steep = rotation_from_ypr(0.0, -90.0 + 70.0, 0.0)
    assert "straight down" in implausible_attitude({1: Pose(steep, _strip()[1])}, set(), free, georef, bundle)
    assert tilt_deg(steep[2]) == pytest.approx(70.0)


def _plane_map(height_above: float, frame: int = 0, shift: float = 0.0, size: int = 256) -> DepthMap:
    """A nadir depth map of flat ground ``height_above`` metres below the camera, which sits
    ``shift`` metres east along the strip."""
    cam = CameraModel(size, size, 60.0, 60.0, (size - 1) / 2, (size - 1) / 2)
    d = np.full((size, size), height_above, np.float32)
    return DepthMap(frame=frame, depth=d, confidence=np.ones_like(d), camera=cam,
                    pose=Pose(NADIR, np.array([shift, 0.0, 100.0])))


def test_a_depth_map_metres_off_the_map_so_far_is_rejected() -> None:
    check = MapConsistency(max_offset_m=5.0)
    assert check.check(_plane_map(100.0), None, Similarity()) is None  # the first map: nothing to compare
    assert check.check(_plane_map(101.0, 1, 10.0), None, Similarity()) is None  # 1 m off: accepted
    reason = check.check(_plane_map(140.0, 2, 20.0), None, Similarity())  # 40 m below the ground so far
    assert reason is not None and "below" in reason
    # The grid lies in the model frame, where maps are fused: a running georeference that moved
    # since the first map (here 40 m up, tilted 2 degrees) neither hides the offset nor makes one.
    from scipy.spatial.transform import Rotation

    moved = Similarity(R=Rotation.from_euler("x", 2.0, degrees=True).as_matrix(), t=np.array([0.0, 0.0, 40.0]))
    assert check.check(_plane_map(140.0, 2, 20.0), None, moved) is not None
    assert check.check(_plane_map(100.5, 3, 20.0), None, moved) is None


def test_a_depth_map_that_contradicts_its_anchors_is_rejected() -> None:
    dm = _plane_map(100.0)
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 255, (50, 2))
    good = Anchors(0, uv, np.full(50, 101.0), np.full(50, 0.5), np.zeros((50, 3)))
    bad = Anchors(0, uv, np.full(50, 150.0), np.full(50, 0.5), np.zeros((50, 3)))
    assert anchor_error(dm, good)[0] == pytest.approx(1 / 101, rel=1e-3)
    check = MapConsistency(max_anchor_error=0.10)
    assert check.check(dm, good, Similarity()) is None
    assert "anchors" in check.check(_plane_map(100.0), bad, Similarity())
