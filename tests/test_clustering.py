"""Footprints, overlaps and cluster boundaries against hand-computed values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from zedmap_gis.clustering import Clusterer, ba_window, footprint, overlap_fraction
from zedmap_gis.flight import FlightState
from zedmap_gis.model import Attitude, CameraModel, Frame

CAM = CameraModel(1000, 800, 1000.0, 1000.0, 499.5, 399.5)


def test_nadir_footprint_is_the_hand_computed_rectangle() -> None:
    # 1000 x 800 px, f = 1000 px, 100 m above ground: 99.9 m x 79.9 m between the
    # centres of the border pixels (OpenCV pixel-centre convention).
    fp = footprint(np.array([10.0, 20.0, 150.0]), 100.0, CAM, yaw_deg=0.0)
    minx, miny, maxx, maxy = fp.bounds
    assert (minx, maxx) == pytest.approx((10 - 49.95, 10 + 49.95))
    assert (miny, maxy) == pytest.approx((20 - 39.95, 20 + 39.95))
    assert fp.area == pytest.approx(99.9 * 79.9)
    # Heading east: the image top points east, so the long side runs north-south.
    fp90 = footprint(np.array([0.0, 0.0, 100.0]), 100.0, CAM, yaw_deg=90.0)
    minx, miny, maxx, maxy = fp90.bounds
    assert (maxx - minx, maxy - miny) == pytest.approx((79.9, 99.9))


def test_tilted_footprint_shifts_forward() -> None:
    # Pitch -80 (10 deg forward of nadir): the centre ray hits 100 * tan(10 deg) ahead.
    fp = footprint(np.zeros(3), 100.0, CAM, yaw_deg=0.0, pitch_deg=-80.0)
    assert fp.centroid.y > 100 * np.tan(np.radians(10.0)) * 0.9
    assert abs(fp.centroid.x) < 1e-6


def test_overlap_fraction_hand_computed() -> None:
    a = footprint(np.array([0.0, 0.0, 0.0]), 100.0, CAM, 0.0)
    b = footprint(np.array([0.0, 50.0, 0.0]), 100.0, CAM, 0.0)
    assert overlap_fraction(a, b) == pytest.approx((79.9 - 50.0) / 79.9)
    c = footprint(np.array([30.0, 50.0, 0.0]), 100.0, CAM, 0.0)
    assert overlap_fraction(a, c) == pytest.approx((99.9 - 30) * (79.9 - 50) / (99.9 * 79.9))
    far = footprint(np.array([500.0, 0.0, 0.0]), 100.0, CAM, 0.0)
    assert overlap_fraction(a, far) == 0.0


def test_ba_window_is_middle_and_neighbours() -> None:
    assert ba_window([3, 4, 5, 6, 7]) == ([4, 5, 6], 5)
    assert ba_window([3, 4, 5, 6]) == ([4, 5, 6], 5)
    assert ba_window([3, 4]) == ([3, 4], 4)
    assert ba_window([9]) == ([9], 9)


def _frame(i: int, x: float, y: float, yaw: float | None = None) -> Frame:
    f = Frame(path=Path(f"f{i}.jpg"), name=f"f{i}.jpg", width=1000, height=800, camera=CAM, index=i)
    f.position = np.array([x, y, 100.0])
    if yaw is not None:
        f.gimbal = Attitude(yaw, -90.0, 0.0)
    return f


def serpentine(strips: int = 3, per_strip: int = 12, step: float = 15.98, side: float = 60.0):
    """Frames of a serpentine flight: strips northwards and southwards, 80 % forward overlap."""
    frames, i = [], 0
    for s in range(strips):
        ys = [k * step for k in range(per_strip)]
        if s % 2:
            ys = ys[::-1]
        for y in ys:
            frames.append(_frame(i, s * side, y, yaw=0.0 if s % 2 == 0 else 180.0))
            i += 1
    return frames


def test_serpentine_clusters_close_on_overlap_and_on_turns() -> None:
    cl = Clusterer(FlightState(flight_height=100.0), min_overlap=0.10)
    emitted_at = {}
    clusters = []
    for f in serpentine():
        for c in cl.push(f):
            emitted_at[c.id] = f.index  # emitted by the frame that closed it, not at the end
            clusters.append(c)
    clusters += cl.flush()
    # Overlap with the first frame: 1, .8, .6, .4, .2, then ~0 < 0.1 -> 5 frames per cluster.
    # A cluster closed on overlap is emitted once the next one has three frames (frame 7).
    assert clusters[0].frames == [0, 1, 2, 3, 4]
    assert clusters[0].reason == "overlap" and emitted_at[0] == 7
    # Frames 10, 11 end the first strip: the turn to the second strip closes the cluster
    # (although frame 12 still overlaps frame 10 sideways) and the two-frame tail joins the
    # cluster before it, so no window sits alone at the strip's end.
    assert clusters[1].frames == [5, 6, 7, 8, 9, 10, 11] and clusters[1].reason == "overlap+turn"
    assert emitted_at[1] == 12 and clusters[1].window == [7, 8, 9]
    assert clusters[2].frames[0] == 12
    for c in clusters:
        xs = {round(float(_x), 3) for _x in [serpentine()[i].position[0] for i in c.frames]}
        assert len(xs) == 1, f"cluster {c.id} spans strips {xs}"
        window, middle = ba_window(c.frames)
        assert c.window == window and c.middle == middle
    assert sum(len(c.frames) for c in clusters) == 36
    assert clusters[-1].reason.endswith("end")
    ov = clusters[0].overlaps
    assert ov[1] == pytest.approx(1 - 15.98 / 79.9, abs=1e-6)


def test_turn_right_after_an_overlap_closure() -> None:
    # The strip ends just after a cluster closed on overlap: the lone last frame of the strip
    # must not be grouped with the first frames of the next strip.
    frames = [_frame(i, 0.0, 15.98 * i, yaw=0.0) for i in range(6)]
    frames += [_frame(6 + k, 60.0, 15.98 * (5 - k), yaw=180.0) for k in range(5)]
    cl = Clusterer(FlightState(flight_height=100.0))
    out = []
    for f in frames:
        out += cl.push(f)
    out += cl.flush()
    assert [c.frames for c in out] == [[0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 10]]
    assert [c.reason for c in out] == ["overlap+turn", "end"]
    assert [c.id for c in out] == [0, 1]


def test_track_heading_without_metadata() -> None:
    # No yaw in metadata: the heading comes from the track; footprints still computed.
    frames = [_frame(i, 0.0, 16.0 * i) for i in range(7)]
    cl = Clusterer(FlightState(flight_height=100.0))
    out = []
    for f in frames:
        out += cl.push(f)
    out += cl.flush()
    # The two frames after the overlap closure are the flight's tail: merged.
    assert out[0].frames == [0, 1, 2, 3, 4, 5, 6] and out[0].reason == "overlap+end"
    assert set(out[0].footprints) == set(range(7))
    assert out[0].overlaps[6] == 0.0


def test_triples_without_gnss() -> None:
    cl = Clusterer(FlightState(), mode="auto")
    out = []
    for i in range(8):
        f = Frame(path=Path(f"{i}.jpg"), name=f"{i}.jpg", width=10, height=10, camera=CAM, index=i)
        out += cl.push(f)
        if i == 2:
            assert [c.frames for c in out] == [[0, 1, 2]]
    out += cl.flush()
    assert [c.frames for c in out] == [[0, 1, 2], [3, 4, 5], [6, 7]]
    assert out[0].window == [0, 1, 2] and out[0].middle == 1 and out[0].reason == "triple"


def test_unknown_height_grows_to_the_cap() -> None:
    cl = Clusterer(FlightState(), max_frames=6)
    out = []
    for i in range(13):
        out += cl.push(_frame(i, 0.0, 16.0 * i, yaw=0.0))
    out += cl.flush()
    assert [len(c.frames) for c in out] == [6, 7]
    assert out[0].reason == "max_frames" and out[1].reason == "max_frames+end"


def test_a_pause_maps_the_open_cluster_and_the_stream_goes_on() -> None:
    frames = serpentine(strips=2)
    cl = Clusterer(FlightState(flight_height=100.0))
    out = []
    for f in frames[:7]:
        out += cl.push(f)
    # Frame 5 closed [0..4] on overlap; it is held until the next cluster has three frames.
    assert out == []
    paused = cl.pause()
    # The two-frame tail [5, 6] joins the held cluster, as at a strip end: no lone window.
    assert [c.frames for c in paused] == [[0, 1, 2, 3, 4, 5, 6]]
    assert paused[0].reason == "overlap+pause" and paused[0].window == [2, 3, 4]
    assert cl.pause() == []  # nothing open: a second pause closes nothing
    out = list(paused)
    for f in frames[7:]:
        out += cl.push(f)
    out += cl.flush()
    # After the pause the strip goes on in new clusters, numbered on.
    assert [c.id for c in out] == list(range(len(out)))
    assert out[1].frames[0] == 7 and out[1].reason == "turn"
    assert sorted(i for c in out for i in c.frames) == list(range(len(frames)))
    for c in out:
        assert len({float(frames[i].position[0]) for i in c.frames}) == 1  # no cluster spans strips


def test_a_pause_right_after_a_closure_emits_both_clusters() -> None:
    frames = serpentine(strips=1)
    cl = Clusterer(FlightState(flight_height=100.0))
    out = []
    for f in frames[:8]:
        out += cl.push(f)
    assert [c.frames for c in out] == [[0, 1, 2, 3, 4]]  # released once [5, 6, 7] has three frames
    paused = cl.pause()
    assert [(c.frames, c.reason) for c in paused] == [([5, 6, 7], "pause")]


def test_without_the_hold_clusters_are_emitted_as_they_close() -> None:
    frames = serpentine(strips=2)
    held = Clusterer(FlightState(flight_height=100.0))
    eager = Clusterer(FlightState(flight_height=100.0), hold_for_tail=False)
    out_held, out_eager, emitted_at = [], [], {}
    for f in frames:
        out_held += held.push(f)
        for c in eager.push(f):
            emitted_at[c.id] = f.index
            out_eager.append(c)
    out_held += held.flush()
    out_eager += eager.flush()
    # [0..4] leaves with frame 5, the frame that closed it, not two frames later.
    assert out_eager[0].frames == [0, 1, 2, 3, 4] and emitted_at[0] == 5
    # The strip's two-frame tail [10, 11] is a cluster of its own, closed by the turn.
    assert [c.frames for c in out_eager[:3]] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 11]]
    assert out_eager[2].reason == "turn" and out_eager[2].window == [10, 11]
    # Held, the same frames give one cluster fewer per strip end; both cover every frame once.
    assert len(out_eager) > len(out_held)
    for out in (out_held, out_eager):
        assert sorted(i for c in out for i in c.frames) == list(range(len(frames)))


def test_after_a_pause_the_heading_comes_from_the_new_track() -> None:
    # No yaw in the metadata: headings come from the track. The drone lands after flying
    # north, and takes off again 200 m to the north-east, flying east.
    before = [_frame(i, 0.0, 16.0 * i) for i in range(4)]
    after = [_frame(4 + k, 200.0 + 16.0 * k, 300.0) for k in range(4)]
    cl = Clusterer(FlightState(flight_height=100.0))
    for f in before:
        cl.push(f)
    cl.pause()
    out = []
    for f in after:
        out += cl.push(f)
    out += cl.flush()
    fps = out[-1].footprints
    first, second = fps[4], fps[5]
    # Same shape, same orientation: the first frame's footprint is the second's, shifted 16 m east.
    assert first.area == pytest.approx(second.area, rel=1e-9)
    shifted = np.asarray(second.exterior.coords) - [16.0, 0.0]
    assert np.abs(np.asarray(first.exterior.coords) - shifted).max() < 1e-6


def test_live_windows_emit_every_frame_on_arrival() -> None:
    # Live windows (zedmap --live): a first pair, then one cluster per frame, emitted by
    # the frame itself (hold_for_tail is ignored: a held window would wait for frames).
    frames = serpentine(strips=2)
    cl = Clusterer(FlightState(flight_height=100.0), live=True, hold_for_tail=True)
    out, emitted_at = [], {}
    for f in frames:
        for c in cl.push(f):
            emitted_at[c.id] = f.index
            out.append(c)
    assert cl.flush() == []  # nothing left open at the end
    assert out[0].frames == [0, 1] and out[0].window == [0, 1] and out[0].middle == 1
    assert [c.frames for c in out[1:]] == [[i] for i in range(2, len(frames))]
    assert all(emitted_at[c.id] == c.frames[-1] for c in out)
    assert all(c.window == c.frames and c.middle == c.frames[0] for c in out[1:])
    assert [c.id for c in out] == list(range(len(out)))
    # After a pause the stream goes on with single frames (the earlier windows anchor them).
    assert cl.pause() == []
    late = cl.push(_frame(99, 0.0, 0.0, yaw=0.0))
    assert [c.frames for c in late] == [[99]]


def test_live_windows_without_gnss_and_a_cap_of_two() -> None:
    cl = Clusterer(FlightState(), mode="triples", live=True)
    out = []
    for i in range(5):
        out += cl.push(Frame(path=Path(f"{i}.jpg"), name=f"{i}.jpg", width=10, height=10, camera=CAM, index=i))
    assert [c.frames for c in out] == [[0, 1], [2], [3], [4]]
    pairs = Clusterer(FlightState(flight_height=100.0), max_frames=2)
    got = []
    for f in serpentine(strips=1, per_strip=7):
        got += pairs.push(f)
    got += pairs.flush()
    assert [c.frames for c in got] == [[0, 1], [2, 3], [4, 5], [6]]
