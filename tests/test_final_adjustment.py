"""The final adjustment's pieces: merging the windows' tie-points, moving PnP-posed members."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from zedmap_gis.bundle.final import WindowTracks, merge_tracks, moved_with
from zedmap_gis.model import Pose


def _pose(rng: np.random.Generator) -> Pose:
    return Pose(R=Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix(), C=rng.normal(0, 10, 3))


def test_points_sharing_a_pixel_are_merged_and_each_pixel_is_observed_once() -> None:
    rng = np.random.default_rng(0)
    poses = {f: _pose(rng) for f in range(4)}
    # Window A: point 0 in frames 0 and 1, point 1 in frames 0 and 1.
    a = WindowTracks(obs_frame=np.array([0, 1, 0, 1]), obs_point=np.array([0, 0, 1, 1]),
                     obs_uv=np.array([[10.0, 20.0], [11.0, 21.0], [50.0, 60.0], [51.0, 61.0]]),
                     points=np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 0.0]]), poses={0: poses[0], 1: poses[1]})
    # Window B: its point 0 is A's point 0 (same pixel of frame 1, up to 1e-4 px), seen again in 2;
    # its point 1 is new (frames 2 and 3).
    b = WindowTracks(obs_frame=np.array([1, 2, 2, 3]), obs_point=np.array([0, 0, 1, 1]),
                     obs_uv=np.array([[11.0001, 21.0], [12.0, 22.0], [70.0, 80.0], [71.0, 81.0]]),
                     points=np.array([[0.1, 0.0, 0.0], [9.0, 9.0, 0.0]]), poses={1: poses[1], 2: poses[2], 3: poses[3]})
    pts, of, op, uv, merged_poses = merge_tracks([a, b])
    assert len(pts) == 3
    assert len(of) == len(uv) == 7  # frame 1's shared pixel once
    by_point = {p: sorted(of[op == p].tolist()) for p in range(3)}
    assert sorted(by_point.values()) == [[0, 1], [0, 1, 2], [2, 3]]
    shared = next(p for p, fr in by_point.items() if fr == [0, 1, 2])
    assert np.allclose(pts[shared], [0.1, 0.0, 0.0])  # the latest window's estimate
    assert set(merged_poses) == {0, 1, 2, 3}


def test_a_member_moves_rigidly_with_its_reference_frame() -> None:
    rng = np.random.default_rng(1)
    ref_old, member = _pose(rng), _pose(rng)
    D = Rotation.from_rotvec([0.01, -0.02, 0.03]).as_matrix()
    t = np.array([0.5, -0.2, 0.1])
    ref_new = Pose(R=ref_old.R @ D.T, C=D @ ref_old.C + t)  # the world moved by X -> D X + t
    new = moved_with(member, ref_old, ref_new)
    assert np.allclose(new.C, D @ member.C + t)
    assert np.allclose(new.R, member.R @ D.T)
    # The member's pose relative to its reference is unchanged.
    assert np.allclose(new.R @ ref_new.R.T, member.R @ ref_old.R.T)
    assert np.allclose(ref_new.R @ (new.C - ref_new.C), ref_old.R @ (member.C - ref_old.C))
    unchanged = moved_with(member, ref_old, ref_old)
    assert np.allclose(unchanged.C, member.C) and np.allclose(unchanged.R, member.R)
