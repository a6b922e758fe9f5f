"""The ``stereo`` depth backend against a simulated flight's true depth, and on real frames.

A small flight (7 frames, one strip, 1024 x 768, true poses) is simulated
once; middle frames 2 and 5 (neighbours 1, 3 and 4, 6: consecutive
three-frame clusters) are processed at 640 px. Anchors come from the true
depth at corner pixels with 0.2 % noise (see
:mod:`zedmap_plugins.depth.stereo.evaluate`). The real-data test runs the
pipeline's own bundle adjustment on the first five Toledo frames and
compares the stereo depth with its anchors.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from zedmap_plugins.depth.stereo.backend import StereoDepth
from zedmap_plugins.depth.stereo.evaluate import (
    SimFlight,
    cross_frame_consistency,
    depth_errors,
    make_request,
    sample_anchors,
    truth_at,
)
from zedmap_plugins.depth.stereo.params import StereoParams

from zedmap_gis.model import Anchors, CameraModel, DepthRequest, Pose, View

WIDTH = 640
MIDDLES = (2, 5)
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> SimFlight:
    from zedmap_gis.simulate import SimParams, simulate

    root = tmp_path_factory.mktemp("stereo_sim")
    simulate(root, SimParams(frames=7, strips=1, width=1024, height=768, seed=5, write_truth_rasters=False))
    return SimFlight.load(root)


@pytest.fixture(scope="module")
def params() -> StereoParams:
    return StereoParams()  # the processing width (WIDTH) is the requests'


@pytest.fixture(scope="module")
def backend(params: StereoParams) -> StereoDepth:
    return StereoDepth(params)


def _truth(flight: SimFlight, name: str, shape: tuple[int, int]) -> np.ndarray:
    return truth_at(flight.true_depth(name), shape[1], shape[0])


@pytest.fixture(scope="module")
def results(flight: SimFlight, backend: StereoDepth) -> dict[int, tuple]:
    out = {}
    for i in MIDDLES:
        names = flight.names
        req = make_request(flight, names[i], [names[i - 1], names[i + 1]], WIDTH, seed=i)
        dm = backend.predict(req)
        out[i] = (req, dm, _truth(flight, names[i], dm.depth.shape))
    return out


def _filled(dm, params: StereoParams) -> np.ndarray:
    return (dm.confidence > 0) & (dm.confidence <= params.fill_confidence)


# ---------------------------------------------------------------------------
def test_ray_grid_is_shared_by_camera_geometry() -> None:
    """The stereo backend and the products ask for the rays of a depth map's camera with
    cameras that differ only in their ``source`` (the products' comes back from the depth
    file): one grid, computed once, equal to ``pixel_rays`` at every pixel, read-only."""
    from zedmap_gis.model import pixel_ray_grid

    cam = CameraModel(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5, k1=-0.08, k2=0.03,
                      source="exif")
    grid = StereoDepth().rays(cam)
    again = pixel_ray_grid(dataclasses.replace(cam, source="depth", guessed=True))
    assert grid.shape == (120, 160, 2) and again.shape == (120, 160, 3)
    assert np.shares_memory(grid, again) and not again.flags.writeable
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.integers(0, 160, 50), rng.integers(0, 120, 50)])
    np.testing.assert_allclose(again[uv[:, 1], uv[:, 0]], cam.pixel_rays(uv.astype(float)), atol=1e-6)
    assert not np.shares_memory(pixel_ray_grid(dataclasses.replace(cam, k1=-0.07)), again)


def test_registered_as_default_cpu_backend() -> None:
    from zedmap_gis.config import DEFAULT_IMPLEMENTATIONS
    from zedmap_gis.plugins import load_registry

    reg = load_registry().get("depth_model", "stereo")
    assert reg.impl.params is StereoParams
    assert reg.impl.resolve_factory() is StereoDepth
    assert reg.impl.available()
    assert DEFAULT_IMPLEMENTATIONS["depth_model"] == "stereo"


def test_output_contract(results: dict[int, tuple]) -> None:
    for req, dm, _ in results.values():
        h, w = req.reference.image.shape[:2]
        assert dm.depth.shape == (h, w) and dm.confidence.shape == (h, w)
        assert dm.depth.dtype == np.float32 and dm.confidence.dtype == np.float32
        assert np.all((dm.confidence >= 0) & (dm.confidence <= 1))
        nan = ~np.isfinite(dm.depth)
        assert np.all(dm.confidence[nan] == 0)
        assert np.all(dm.confidence[~nan] > 0)
        assert np.all(dm.depth[~nan] > 0)
        assert dm.camera == req.reference.camera
        assert dm.pose is req.reference.pose
        assert dm.image is req.reference.image
        assert dm.frame == req.reference.frame and dm.backend == "stereo"
        for key in ("timings", "valid_fraction", "filled_fraction", "anchor_agreement", "pairs"):
            assert key in dm.info
        assert all("disparity_range" in p for p in dm.info["pairs"])
        assert math.isclose(dm.info["valid_fraction"], dm.valid_fraction())


def test_accuracy_on_simulated_flight(results: dict[int, tuple]) -> None:
    for i, (_, dm, truth) in results.items():
        e = depth_errors(dm, truth)
        assert e["median_rel_textured"] <= 0.01, (i, e)
        assert e["median_rel"] <= 0.03, (i, e)
        assert e["valid"] >= 0.90, (i, e)


def test_filled_pixels_have_anchor_support(results: dict[int, tuple], params: StereoParams) -> None:
    any_filled = False
    for req, dm, _ in results.values():
        filled = _filled(dm, params)
        any_filled |= bool(filled.any())
        v, u = np.nonzero(filled)
        if len(v) == 0:
            continue
        tree = cKDTree(req.anchors.uv)
        radius = dm.info["fill_radius_px"]
        assert radius == pytest.approx(params.fill_radius * WIDTH / 1024)
        counts = np.array([len(n) for n in tree.query_ball_point(np.column_stack([u, v]), radius)])
        assert counts.min() >= params.fill_min_anchors
    assert any_filled, "expected some filled pixels on the simulated flight"


def test_confidence_lower_on_filled(results: dict[int, tuple], params: StereoParams) -> None:
    for _, dm, _ in results.values():
        filled = _filled(dm, params)
        stereo = dm.confidence > params.fill_confidence
        assert filled.any() and stereo.any()
        assert dm.confidence[filled].max() < dm.confidence[stereo].min()
        assert dm.confidence[filled].mean() < dm.confidence[stereo].mean()


def test_no_fill_without_anchors(flight: SimFlight, backend: StereoDepth, params: StereoParams) -> None:
    """Anchors removed from the left half: no filled pixel farther than the radius from the rest."""
    names = flight.names
    full = sample_anchors(flight, names[2], seed=2)
    keep = full.uv[:, 0] >= flight.camera.width / 2
    part = Anchors(full.frame, full.uv[keep], full.depth[keep], full.sigma[keep], full.points[keep])
    req = make_request(flight, names[2], [names[1], names[3]], WIDTH, anchors=part)
    dm = backend.predict(req)
    v, u = np.nonzero(_filled(dm, params))
    if len(v):
        dist, _ = cKDTree(req.anchors.uv).query(np.column_stack([u, v]))
        assert dist.max() <= dm.info["fill_radius_px"]
    # Stereo still works where there are no anchors (the range comes from the others).
    assert np.isfinite(dm.depth[:, : WIDTH // 3]).mean() > 0.8


def test_without_anchors_no_fill(flight: SimFlight, backend: StereoDepth, params: StereoParams) -> None:
    """No anchors: the range comes from a coarse search, nothing is filled."""
    names = flight.names
    empty = Anchors(2, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
    req = make_request(flight, names[2], [names[1], names[3]], WIDTH, anchors=empty)
    dm = backend.predict(req)
    assert {p["disparity_range"]["source"] for p in dm.info["pairs"]} == {"coarse"}
    assert not _filled(dm, params).any()
    e = depth_errors(dm, _truth(flight, names[2], dm.depth.shape))
    assert e["valid"] >= 0.7 and e["median_rel_textured"] <= 0.01, e


def test_cross_frame_height_consistency(results: dict[int, tuple]) -> None:
    (_, a, _), (_, b, _) = results[MIDDLES[0]], results[MIDDLES[1]]
    c = cross_frame_consistency(a, b)
    assert c["cells"] > 10000
    assert c["mean_abs_m"] <= 2.0 * c["gsd_m"], c


def test_robust_to_bad_anchors(flight: SimFlight, backend: StereoDepth) -> None:
    i = MIDDLES[1]
    names = flight.names
    req = make_request(flight, names[i], [names[i - 1], names[i + 1]], WIDTH, seed=11, bad_fraction=0.05)
    dm = backend.predict(req)
    e = depth_errors(dm, _truth(flight, names[i], dm.depth.shape))
    assert e["median_rel_textured"] <= 0.01, e
    assert e["median_rel"] <= 0.03, e
    assert e["valid"] >= 0.90, e
    assert dm.info["anchors"]["isolated"] >= 0.5 * 0.05 * dm.info["anchors"]["input"]


@pytest.mark.parametrize("side", [-1, 1], ids=["previous-only", "next-only"])
def test_single_neighbour_either_side(flight: SimFlight, backend: StereoDepth, side: int) -> None:
    i = MIDDLES[0]
    names = flight.names
    req = make_request(flight, names[i], [names[i + side]], WIDTH, seed=i)
    dm = backend.predict(req)
    e = depth_errors(dm, _truth(flight, names[i], dm.depth.shape))
    assert len(dm.info["pairs"]) == 1
    assert e["valid"] >= 0.7, e
    assert e["median_rel_textured"] <= 0.01, e


def test_neighbour_order_does_not_matter(results: dict[int, tuple], backend: StereoDepth) -> None:
    req, dm, _ = results[MIDDLES[0]]
    swapped = dataclasses.replace(req, neighbours=list(reversed(req.neighbours)))
    dm2 = backend.predict(swapped)
    np.testing.assert_allclose(dm2.depth, dm.depth, rtol=1e-5, equal_nan=True)


def _rotate_view(view: View, k: int) -> View:
    """The view turned by ``k`` quarter turns counter-clockwise (np.rot90), with its camera and pose."""
    img, cam, R = view.image, view.camera, np.asarray(view.pose.R)
    for _ in range(k % 4):
        assert cam.p1 == cam.p2 == 0.0
        img = np.ascontiguousarray(np.rot90(img))
        cam = dataclasses.replace(cam, width=cam.height, height=cam.width, fx=cam.fy, fy=cam.fx,
                                  cx=cam.cy, cy=cam.width - 1 - cam.cx)
        R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ R
    return View(view.frame, img, cam, Pose(R, view.pose.C))


def _rotate_uv(uv: np.ndarray, cam: CameraModel, k: int) -> np.ndarray:
    """Pixels of ``cam``'s image after ``k`` counter-clockwise quarter turns (np.rot90)."""
    w, h = cam.width, cam.height
    for _ in range(k % 4):
        uv = np.column_stack([uv[:, 1], w - 1 - uv[:, 0]])
        w, h = h, w
    return uv


@pytest.mark.parametrize("k", [1, 2])
def test_any_flight_direction(results: dict[int, tuple], backend: StereoDepth, k: int) -> None:
    """Frames turned by 90 / 180 degrees: baselines along the image's x axis, either sign."""
    req, _, truth = results[MIDDLES[0]]
    ref = _rotate_view(req.reference, k)
    nbs = [_rotate_view(v, k) for v in req.neighbours]
    a = req.anchors
    anchors = Anchors(a.frame, _rotate_uv(a.uv, req.reference.camera, k), a.depth, a.sigma, a.points)
    dm = backend.predict(DepthRequest(req.cluster, ref, nbs, anchors))
    turns = {p["quarter_turns"] for p in dm.info["pairs"]}
    assert turns == ({0, 2} if k % 2 else {1, 3}), turns
    e = depth_errors(dm, np.ascontiguousarray(np.rot90(truth, k)))
    assert e["median_rel_textured"] <= 0.01, e
    assert e["valid"] >= 0.90, e


# ---------------------------------------------------------------------------
@pytest.mark.skipif(not (DATA / "toledo" / "images").is_dir(), reason="../shared/data/toledo is absent")
def test_real_toledo_agrees_with_ba_anchors(tmp_path: Path) -> None:
    """The pipeline's BA on the first five Toledo frames, then stereo at 640 px vs. its anchors."""
    from zedmap_plugins.depth.stereo.merge import sample_at

    from zedmap_gis.config import load_config
    from zedmap_gis.depth import build_request
    from zedmap_gis.pipeline import Runner
    from zedmap_gis.plugins import load_registry

    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((DATA / "toledo" / "images").iterdir())[:5]:
        (images / p.name).symlink_to(p.resolve())
    reg = load_registry()
    cfg = load_config(reg, None, {"input": {"images": str(images)}}, stop_after="ba")
    runner = Runner(cfg, reg, tmp_path / "out", stop_after="ba")
    runner.run(sorted(images.iterdir()))
    windows = {w.cluster: w for w in runner.windows if not w.fallback and w.anchors is not None}
    assert windows, "the bundle adjustment produced no window with anchors"
    backend = StereoDepth(StereoParams())
    for cluster in runner.clusters:
        if cluster.id not in windows:
            continue
        req = build_request(cluster, windows[cluster.id], runner.frames, WIDTH)
        if not req.neighbours:
            continue
        dm = backend.predict(req)
        stereo = np.where(dm.confidence > backend.params.fill_confidence, dm.depth, np.nan)
        z = sample_at(stereo, req.anchors.uv)
        rel = np.abs(z - req.anchors.depth) / req.anchors.depth
        ok = np.isfinite(rel)
        assert ok.sum() >= 100
        assert np.median(rel[ok]) <= 0.02, (cluster.id, float(np.median(rel[ok])))
        assert dm.valid_fraction() >= 0.6


def test_cpu_only_backend_never_looks_for_a_gpu(monkeypatch: pytest.MonkeyPatch) -> None:
    """``device = "auto"`` with the CPU-only stereo backend gives the CPU without importing torch;
    a backend that can use CUDA asks torch (here a torch that must not be touched)."""
    import sys

    from zedmap_gis.depth import depth_device
    from zedmap_gis.plugins import load_registry

    class Untouchable:
        def __getattr__(self, name: str) -> None:
            raise AssertionError(f"torch.{name} used")

    monkeypatch.setitem(sys.modules, "torch", Untouchable())
    stereo = load_registry().get("depth_model", "stereo").impl
    assert stereo.devices == ("cpu",)
    assert depth_device("auto", stereo.devices) == "cpu"
    assert depth_device("cpu", ("cpu", "cuda")) == "cpu"
    with pytest.raises(AssertionError, match=r"torch\.cuda"):
        depth_device("auto", ("cpu", "cuda"))


def test_anchor_confirmed_needs_an_agreeing_anchor_nearby() -> None:
    from zedmap_plugins.depth.stereo.anchors import CleanAnchors
    from zedmap_plugins.depth.stereo.merge import anchor_confirmed

    depth = np.full((100, 200), 100.0, np.float32)
    depth[:, 100:] = 130.0  # a second surface on the right half
    uv = np.array([[40.0, 50.0], [150.0, 50.0]])
    anchors = CleanAnchors(uv=uv, depth=np.array([100.5, 100.0]), sigma=np.array([0.1, 0.1]),
                           rays=np.zeros((2, 3)), n_input=2, n_outside=0, n_isolated=0)
    ok = anchor_confirmed(depth, np.ones(depth.shape, bool), anchors, rel_tol=0.02, radius=24.0)
    assert ok[50, 40] and ok[50, 60] and ok[30, 30]  # within 24 px of the agreeing anchor
    assert not ok[50, 90] and not ok[5, 5]  # farther than 24 px from it
    assert not ok[50, 150] and not ok[50, 120]  # the anchor there disagrees (130 against 100 m)
    masked = anchor_confirmed(depth, np.zeros(depth.shape, bool), anchors)
    assert not masked.any()


def test_partners_behind_the_frame_keep_only_confirmed_depths(
    flight: SimFlight, backend: StereoDepth, params: StereoParams,
) -> None:
    # A live window: both partners precede the frame (min_views 2). What only one pair
    # sees is dropped unless an anchor confirms it, and it is not filled either.
    names = flight.names
    for i in (2, 4):
        req = make_request(flight, names[i], [names[i - 1], names[i - 2]], WIDTH, seed=i)
        one = backend.predict(req)
        two = backend.predict(dataclasses.replace(req, min_views=2))
        assert one.info["min_views"] == 1 and "unconfirmed_dropped" not in one.info["merge"]
        assert two.info["min_views"] == 2 and two.info["merge"]["unconfirmed_dropped"] > 0.01
        stereo1 = one.confidence > params.fill_confidence
        stereo2 = two.confidence > params.fill_confidence
        assert (stereo2 & ~stereo1).sum() <= 0.01 * stereo2.sum()
        dropped = stereo1 & ~stereo2
        assert dropped.mean() > 0.01
        assert not (np.isfinite(two.depth) & dropped).any()  # not filled
        truth = _truth(flight, names[i], two.depth.shape)
        with np.errstate(invalid="ignore"):
            wrong = np.abs(one.depth - truth) / truth > 0.05
        # What is dropped is wrong more often than what is kept (measured 2-6 % against 1 %).
        assert wrong[dropped].mean() > 1.5 * wrong[stereo2].mean(), (i, wrong[dropped].mean(), wrong[stereo2].mean())
        assert depth_errors(two, truth)["median_rel_textured"] <= 0.01
