"""Depth maps for more frames of a cluster (``depth.frames``), and the completeness ceiling.

The paper fuses one depth map per cluster (the middle frame); ground that
buildings and trees hide from it stays empty. ``window`` adds the middle's
two bundle-adjusted neighbours, ``all`` every posed member, ``cover`` (the
default) the frames that add ground two or more frames see. On the simulated
flight (GNSS noise 2 m / 3 m) the extra maps must be as accurate as the
middle's and must fill the ground the middle frames cannot see.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from zedmap_gis.config import load_config
from zedmap_gis.depth import depth_frames, load_depth
from zedmap_gis.errors import ZedmapError
from zedmap_gis.io.cog import read_raster
from zedmap_gis.metrics import compare_dsm
from zedmap_gis.model import BAStats, Cluster, Pose, Raster, WindowResult
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry
from zedmap_gis.simulate.visibility import seen_completeness


def _run(sim, out, frames: str):
    reg = load_registry()
    over = {"input": {"images": str(sim.images_dir), "gnss": str(sim.gnss_csv), "camera": str(sim.camera_json)},
            "depth": {"frames": frames}}
    cfg = load_config(reg, None, over)
    runner = Runner(cfg, reg, out)
    summary = runner.run(sorted(sim.images))
    return runner, summary


@pytest.fixture(scope="module")
def runs(sim_flight, tmp_path_factory):
    return {mode: _run(sim_flight, tmp_path_factory.mktemp(f"frames_{mode}"), mode)
            for mode in ("middle", "window", "cover")}


def _names(summary, records) -> list[str]:
    names = {f.index: f.name for f in summary.frames}
    return [names[r["frame"]] for r in records]


def _offset(out, sim) -> tuple[float, float]:
    off = compare_dsm(read_raster(out / "dsm.tif"), read_raster(sim.dsm), align="xyz")["offset"]
    return off["dx"], off["dy"]


def test_depth_frames_selection() -> None:
    cluster = Cluster(id=0, frames=[10, 11, 12, 13, 14], window=[11, 12, 13], middle=12)
    pose = Pose(np.eye(3), np.zeros(3))
    result = WindowResult(cluster=0, poses={f: pose for f in (8, 9, 11, 12, 13)}, stats=BAStats("t", True),
                          points=np.zeros((0, 3)), fixed=[8, 9], localized={10: pose, 14: pose})
    assert depth_frames(cluster, result, "middle") == [12]
    assert depth_frames(cluster, result, "window") == [12, 11, 13]
    assert depth_frames(cluster, result, "all") == [12, 11, 13, 10, 14]
    from zedmap_gis.depth import _partners

    # One partner on each side, bundle-adjusted frames first (the pose anchor 9 before 10).
    assert _partners(11, cluster, result) == [9, 12]
    assert _partners(13, cluster, result) == [12, 14]
    assert _partners(14, cluster, result) == [13, 12]
    from zedmap_gis.depth import middle_partners

    # The middle's partners: its BA neighbours, then the PnP-posed members, then the anchors.
    assert middle_partners(cluster, result) == [11, 13]
    assert middle_partners(cluster, result, 1) == [11]
    assert middle_partners(cluster, result, 4) == [11, 13, 10, 14]
    assert middle_partners(cluster, result, 9) == [11, 13, 10, 14, 9, 8]


def test_bad_frames_value_is_a_config_error(sim_flight) -> None:
    with pytest.raises(ZedmapError, match="frames"):
        load_config(load_registry(), None, {"input": {"images": str(sim_flight.images_dir)},
                                            "depth": {"frames": "every"}})
    with pytest.raises(ZedmapError, match="partners"):
        load_config(load_registry(), None, {"input": {"images": str(sim_flight.images_dir)},
                                            "depth": {"partners": 0}})
    with pytest.raises(ZedmapError, match="max_waiting"):
        load_config(load_registry(), None, {"input": {"images": str(sim_flight.images_dir)},
                                            "depth": {"max_waiting": -1}})


def test_window_mode_fuses_every_window_frame(runs, sim_flight) -> None:
    runner, summary = runs["window"]
    by_cluster: dict[int, list[int]] = {}
    for r in summary.depth_maps:
        by_cluster.setdefault(r["cluster"], []).append(r["frame"])
    for c, w in zip(summary.clusters, summary.windows, strict=True):
        expected = {f for f in c.window if f in w.poses}
        assert set(by_cluster[c.id]) == expected, (c.id, by_cluster[c.id], expected)
    # Every extra map is as accurate as the middle one (true depth, residual global scale removed).
    for r in summary.depth_maps:
        dm = load_depth(r["path"])
        truth = np.load(sim_flight.depth[runner.frames[dm.frame].name])
        assert truth.shape == dm.depth.shape
        ok = np.isfinite(dm.depth) & np.isfinite(truth)
        assert ok.mean() > 0.6, (r["path"], ok.mean())
        ratio = dm.depth[ok] / truth[ok]
        rel = np.abs(ratio / np.median(ratio) - 1.0)
        assert np.median(rel) < 0.005 and np.mean(rel > 0.05) < 0.03, (r["path"], np.median(rel))


def test_more_views_fill_what_the_middle_frames_cannot_see(runs, sim_flight) -> None:
    """Over the ground the middle frames see, the window mode's DSM is more complete."""
    _, s_mid = runs["middle"]
    _, s_win = runs["window"]
    middles = _names(s_mid, s_mid.depth_maps)
    assert len(middles) == len(s_mid.clusters)
    c_mid = seen_completeness(read_raster(s_mid.out_dir / "dsm.tif"), sim_flight, middles,
                              _offset(s_mid.out_dir, sim_flight))
    c_win = seen_completeness(read_raster(s_win.out_dir / "dsm.tif"), sim_flight, middles,
                              _offset(s_win.out_dir, sim_flight))
    print(f"completeness of the middle frames' ground: middle {c_mid['completeness_of_seen']:.3f}, "
          f"window {c_win['completeness_of_seen']:.3f}")
    assert c_mid["completeness_of_seen"] >= 0.90
    assert c_win["completeness_of_seen"] >= c_mid["completeness_of_seen"] + 0.01
    own = seen_completeness(read_raster(s_win.out_dir / "dsm.tif"), sim_flight, _names(s_win, s_win.depth_maps),
                            _offset(s_win.out_dir, sim_flight))
    assert own["seen_cells"] > c_win["seen_cells"]  # the neighbours see more ground
    # ... some of it at the flight's ends, where no other frame sees it for stereo
    # (measured 0.83 over all the window frames see, against 0.97 over the middles').
    assert own["completeness_of_seen"] >= 0.80


def test_seen_completeness_bounds(sim_flight) -> None:
    """The truth itself is complete over what is seen; an empty DSM is not."""
    from zedmap_gis.metrics import aggregate_max

    names = sim_flight.frame_names[:3]
    truth = aggregate_max(read_raster(sim_flight.dsm), 0.2)
    full = seen_completeness(truth, sim_flight, names)
    assert full["completeness_of_seen"] == pytest.approx(1.0)
    assert 0.05 < full["seen_fraction_of_truth"] < 0.9  # three frames see part of the area, not all of it
    empty = Raster(np.full_like(truth.data, -9999.0), truth.transform, truth.crs, -9999.0)
    assert seen_completeness(empty, sim_flight, names)["completeness_of_seen"] == 0.0
    more = seen_completeness(truth, sim_flight, sim_flight.frame_names[:6])
    assert more["seen_cells"] > full["seen_cells"]


def test_a_short_window_takes_its_nearest_pose_anchors_as_stereo_partners(tmp_path) -> None:
    # A live window (one frame, zedmap --live) or a two-frame one: the middle frame's
    # stereo partners are made up to two by the pose anchors nearest in the stream,
    # not by every anchor (four by default), which would double the matching time.
    import cv2

    from zedmap_gis.depth import build_request
    from zedmap_gis.model import Anchors, CameraModel, Frame

    cam = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5)
    frames = {}
    for i in range(16, 22):
        path = tmp_path / f"f{i}.png"
        cv2.imwrite(str(path), np.full((48, 64, 3), 10 * i % 255, np.uint8))
        frames[i] = Frame(path=path, name=path.name, width=64, height=48, camera=cam, index=i)
    pose = Pose(np.eye(3), np.zeros(3))
    empty = Anchors(21, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))

    def request(window: list[int], fixed: list[int]):
        cluster = Cluster(id=3, frames=window, window=window, middle=window[len(window) // 2])
        result = WindowResult(cluster=3, poses={f: pose for f in window + fixed}, stats=BAStats("t", True),
                              points=np.zeros((0, 3)), fixed=fixed, anchors=empty, camera=cam)
        return build_request(cluster, result, frames, width=64)

    def partners(window: list[int], fixed: list[int]) -> list[int]:
        return [v.frame for v in request(window, fixed).neighbours]

    assert partners([21], [16, 17, 19, 20]) == [20, 19]
    assert partners([20, 21], [16, 17, 18, 19]) == [20, 19]
    assert partners([18, 19, 20], [16, 17]) == [18, 20]  # a full window: its own neighbours
    # Partners that all lie behind the frame: what only one of them sees needs a second
    # opinion (DepthRequest.min_views); a full window's middle has one on either side.
    assert request([21], [16, 17, 19, 20]).min_views == 2
    assert request([20, 21], [16, 17, 18, 19]).min_views == 2
    assert request([18, 19, 20], [16, 17]).min_views == 1


def test_cover_maps_more_of_the_ground_two_frames_see_as_accurately(runs, sim_flight) -> None:
    """The default ``cover`` mode maps ground two or more frames see that the middle frames'
    maps leave empty, with the DSM as accurate against the truth."""
    from zedmap_gis.metrics import run_coverage

    _, s_mid = runs["middle"]
    _, s_cov = runs["cover"]
    assert len(s_mid.depth_maps) == len(s_mid.clusters) < len(s_cov.depth_maps)
    mapped = {(r["cluster"], r["frame"]) for r in s_cov.depth_maps}
    assert all((c.id, c.middle) in mapped for c in s_cov.clusters)
    rep = {m: json.loads((s.out_dir / "report.json").read_text())["coverage"]
           for m, s in (("middle", s_mid), ("cover", s_cov))}
    print(f"ground two or more frames see, DSM covers: middle {rep['middle']['fraction']:.3f} "
          f"({len(s_mid.depth_maps)} maps), cover {rep['cover']['fraction']:.3f} ({len(s_cov.depth_maps)} maps)")
    assert rep["cover"]["fraction"] >= rep["middle"]["fraction"] + 0.04
    assert rep["cover"]["area_m2"] == pytest.approx(rep["middle"]["area_m2"], rel=0.02)  # the same ground
    # The report's number is the metric of the products on disk (poses.json + dsm.tif).
    assert run_coverage(s_cov.out_dir)["fraction"] == pytest.approx(rep["cover"]["fraction"], abs=0.002)
    assert "The ground two or more frames see" in (s_cov.out_dir / "report.html").read_text()
    # Against the truth: more of it, as accurately (robust errors within 10 %; see the test's notes).
    truth = read_raster(sim_flight.dsm)
    c = {m: compare_dsm(read_raster(s.out_dir / "dsm.tif"), truth, align="xyz") for m, s in
         (("middle", s_mid), ("cover", s_cov))}
    print({m: {k: round(v["aligned"][k], 3) for k in ("nmad", "abs_p68", "rmse")} | {
        "completeness": round(v["completeness"], 3)} for m, v in c.items()})
    assert c["cover"]["completeness"] >= c["middle"]["completeness"] + 0.01
    for k in ("nmad", "abs_p68"):
        assert c["cover"]["aligned"][k] <= 1.1 * c["middle"]["aligned"][k], k
