"""Feature matching for the bundle-adjustment windows: plugins ``orb`` / ``sift`` and the
core in :mod:`zedmap_gis.matching` (feature cache, essential-matrix verification, tracks).

Real-data tests run on three consecutive frames of each flight in ``../shared/data``
at a quarter of full resolution. Brighton: frames DJI_0030-0032 (third strip: road,
lawn, trees); its first strip (DJI_0018-0023) is mostly closed forest canopy, where
ORB finds only 60-110 verified matches per pair and SIFT 100-200 (see
``test_forest_canopy_sift``).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import DATA
from scipy.spatial import cKDTree
from zedmap_plugins.matchers.nn import mutual_ratio_match
from zedmap_plugins.matchers.orb import OrbMatcher, OrbParams
from zedmap_plugins.matchers.sift import SiftMatcher, SiftParams
from zedmap_plugins.matchers.spread import cell_counts, fair_cap, select_spread

from zedmap_gis.config import MatchingConfig, build_dataclass
from zedmap_gis.frames import read_camera_file, read_frame, resolve_camera
from zedmap_gis.geometry import rotation_from_ypr
from zedmap_gis.matching import (
    FeatureStore,
    PairMatches,
    Tracks,
    build_tracks,
    match_window,
    sampson_distance,
    verify_pair,
)
from zedmap_gis.model import CameraModel, Features, Frame
from zedmap_gis.plugins import load_registry
from zedmap_gis.stages import Matcher, MatcherParams

MATCHERS = {"orb": (OrbMatcher, OrbParams), "sift": (SiftMatcher, SiftParams)}
DS = 0.25  # matching scale of the real-data tests (the pipeline default is 0.5)


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------
def texture(h: int, w: int, seed: int = 0, amp: float = 50.0, blur: float = 1.5) -> np.ndarray:
    """Smooth random texture, float, zero mean, std ``amp``."""
    rng = np.random.default_rng(seed)
    n = rng.normal(0.0, 1.0, (h // 3 + 1, w // 3 + 1)).astype(np.float32)
    t = cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    t = cv2.GaussianBlur(t, (0, 0), blur)
    return t / t.std() * amp


def as_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img + 128.0, 0, 255).astype(np.uint8)


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    c = float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


class CountingMatcher:
    """Wraps a matcher and counts ``extract`` calls (optionally slowed down)."""

    def __init__(self, inner: Matcher, delay: float = 0.0) -> None:
        self.inner = inner
        self.delay = delay
        self.calls: list[int] = []
        self._lock = threading.Lock()

    def extract(self, frame: int, gray: np.ndarray, scale: float) -> Features:
        with self._lock:
            self.calls.append(frame)
        if self.delay:
            time.sleep(self.delay)
        return self.inner.extract(frame, gray, scale)

    def match(self, a: Features, b: Features) -> np.ndarray:
        return self.inner.match(a, b)


def write_crops(folder: Path, n: int, size: tuple[int, int] = (640, 480), step: int = 60) -> list[Frame]:
    """``n`` overlapping crops of one texture, shifted by ``step`` pixels (PNG frames)."""
    w, h = size
    big = as_u8(texture(h, w + step * n, seed=3, amp=45.0))
    frames = []
    for i in range(n):
        path = folder / f"crop_{i}.png"
        cv2.imwrite(str(path), big[:, i * step : i * step + w])
        frames.append(Frame(path=path, name=path.name, width=w, height=h, index=i))
    return frames


# --------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------
def test_plugins_registered_through_entry_points() -> None:
    reg = load_registry()
    assert {"orb", "sift"} <= set(reg.names("matcher"))
    for name, (cls, params) in MATCHERS.items():
        r = reg.get("matcher", name)
        assert r.impl.params_type is params
        assert issubclass(params, MatcherParams)
        assert r.impl.summary
        p = build_dataclass(params, {"max_features": 1500, "grid": 6}, "matcher")
        m = reg.create("matcher", name, p, None)
        assert isinstance(m, cls) and isinstance(m, Matcher)
        assert m.params.max_features == 1500
    # Base parameters are accepted too (plugin fields take their defaults).
    assert OrbMatcher(MatcherParams(max_features=10)).params.fast_threshold == 20


# --------------------------------------------------------------------------
# Spreading and putative matching (unit level)
# --------------------------------------------------------------------------
def test_fair_cap_and_select_spread() -> None:
    assert fair_cap(np.array([10, 10, 10]), 30) == 10
    assert fair_cap(np.array([1, 50, 50]), 41) == 20
    assert fair_cap(np.array([0, 0, 5]), 100) == 5
    rng = np.random.default_rng(0)
    # 2000 strong points crowded in one corner, 300 weak ones over the whole image.
    crowd = rng.uniform(0, 100, (2000, 2))
    spread = rng.uniform(0, 800, (300, 2))
    uv = np.vstack([crowd, spread])
    resp = np.concatenate([rng.uniform(10, 20, 2000), rng.uniform(0, 1, 300)])
    keep = select_spread(uv, resp, 800, 800, 8, 400)
    assert len(keep) == 400 and len(set(keep.tolist())) == 400
    counts = cell_counts(uv[keep], 800, 800, 8)
    # Water filling: the sparse cells keep all their (weak) points, the crowded corner
    # cell gets only what is left of the budget.
    assert (keep >= 2000).sum() >= 285
    assert counts[0, 0] <= 400 - 285
    assert np.all(np.diff(resp[keep]) <= 0)  # strongest first
    assert len(select_spread(uv[:10], resp[:10], 800, 800, 8, 400)) == 10


def test_mutual_ratio_match_float_and_binary() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 64)).astype(np.float32)
    perm = rng.permutation(300)
    b = np.vstack([a[perm] + 0.05 * rng.normal(size=(300, 64)), rng.normal(size=(100, 64))])
    b = b.astype(np.float32)
    # Descriptor 7 of a gets a near-twin in b: ambiguous, must fail the ratio test.
    twin = np.flatnonzero(perm == 7)[0]
    b = np.vstack([b, b[twin] + 0.01]).astype(np.float32)
    m = mutual_ratio_match(a, b, 0.8, binary=False, block_rows=64)  # several row blocks
    got = dict(m.tolist())
    assert 7 not in got
    assert len(got) == 299
    assert all(perm[j] == i for i, j in got.items())

    # Binary: 256-bit descriptors with 10 flipped bits, Hamming distance.
    da = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    flips = np.zeros((500, 256), dtype=np.uint8)
    for r in range(500):
        flips[r, rng.choice(256, 10, replace=False)] = 1
    perm = rng.permutation(500)
    db = np.bitwise_xor(da, np.packbits(flips, axis=1))[perm]  # db[j] ~ da[perm[j]]
    m = mutual_ratio_match(da, db, 0.8, binary=True)
    assert len(m) == 500
    assert np.all(perm[m[:, 1]] == m[:, 0])
    # Mutual check: a point of a whose best match prefers another point of a is dropped.
    a2 = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 10.0]], np.float32)
    b2 = np.array([[0.9, 0.0], [20.0, 20.0]], np.float32)
    m2 = mutual_ratio_match(a2, b2, 0.99, binary=False)
    assert m2.tolist() == [[1, 0]]
    assert mutual_ratio_match(a2[:0], b2, 0.8, binary=False).shape == (0, 2)


@pytest.mark.parametrize("name", ["orb", "sift"])
def test_keypoints_in_full_resolution_pixel_centre_convention(name: str) -> None:
    """Keypoints from a half-size copy land where the full-size run puts them, and a
    flipped image gives mirrored keypoints ``W - 1 - u`` (pixel-centre convention)."""
    cls, params = MATCHERS[name]
    h, w = 600, 800
    img = as_u8(texture(h, w, seed=5, amp=45.0, blur=3.0))
    m = cls(params(max_features=1500))
    full = m.extract(0, img, 1.0)
    half = m.extract(1, cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA), 0.5)
    pairs = m.match(full, half)
    d = half.keypoints[pairs[:, 1]] - full.keypoints[pairs[:, 0]]
    d = d[np.linalg.norm(d, axis=1) < 3.0]
    assert len(d) > 200
    assert np.all(np.abs(np.median(d, axis=0)) < 0.1)  # naive u / s would be off by 0.25-0.5 px
    assert np.all(half.scales > 0) and half.binary == (name == "orb")

    flipped = m.extract(2, np.ascontiguousarray(img[::-1, ::-1]), 1.0)
    mirrored = np.column_stack([w - 1 - flipped.keypoints[:, 0], h - 1 - flipped.keypoints[:, 1]])
    dist, idx = cKDTree(mirrored).query(full.keypoints)
    near = dist < 1.0
    assert near.mean() > 0.8
    assert np.all(np.abs(np.median(mirrored[idx[near]] - full.keypoints[near], axis=0)) < 0.05)


@pytest.mark.parametrize("name", ["orb", "sift"])
def test_weak_texture_cells_still_get_features(name: str) -> None:
    """Left half strongly textured, right half a faint texture (std 4 grey levels): the
    per-cell quotas with a lower threshold in weak cells keep features on the right."""
    cls, params = MATCHERS[name]
    h, w = 600, 800
    img = np.where(np.arange(w)[None, :] < w // 2, texture(h, w, 1, 50.0), texture(h, w, 2, 4.0))
    img = as_u8(img)
    feats = cls(params(max_features=1000, grid=4)).extract(0, img, 1.0)
    assert len(feats.keypoints) == 1000
    counts = cell_counts(feats.keypoints, w, h, 4)
    assert counts.min() >= 40 and counts.max() <= 90  # fair share 62.5 in each of 16 cells
    # Without the weak-cell mechanism (one global threshold) the faint half is empty.
    strict = {"weak_fast_threshold": 20} if name == "orb" else {"contrast_threshold": 0.04}
    feats = cls(params(max_features=1000, grid=4, **strict)).extract(0, img, 1.0)
    assert (feats.keypoints[:, 0] > w / 2).sum() < 10


# --------------------------------------------------------------------------
# Geometric verification (synthetic, exact ground truth)
# --------------------------------------------------------------------------
def synthetic_pair(
    n: int = 800, outliers: float = 0.3, noise_px: float = 0.4, seed: int = 0
) -> tuple[Features, Features, np.ndarray, CameraModel, np.ndarray, np.ndarray, np.ndarray]:
    """Two views of random 3-D points: a distorted full-resolution camera, known pose."""
    rng = np.random.default_rng(seed)
    cam = CameraModel(4000, 3000, 2900.0, 2900.0, 2010.0, 1490.0,
                      k1=-0.11, k2=0.05, p1=3e-4, p2=-2e-4, k3=-0.01, source="synthetic")
    # Camera a at the origin looking down +z; b: 8 m to the side, turned a few degrees.
    R = rotation_from_ypr(4.0, -87.0, 2.0) @ rotation_from_ypr(0.0, -90.0, 0.0).T
    C_b = np.array([6.0, 5.0, 0.8])
    t = -R @ C_b
    X = np.column_stack([rng.uniform(-30, 30, 3 * n), rng.uniform(-22, 22, 3 * n),
                         rng.uniform(35, 60, 3 * n)])
    ua = cam.project(X)
    ub = cam.project(X @ R.T + t)
    inside = np.all((ua > 0) & (ua < [4000, 3000]) & (ub > 0) & (ub < [4000, 3000]), axis=1)
    ua, ub = ua[inside][:n], ub[inside][:n]
    n = len(ua)
    ua = ua + rng.normal(0, noise_px, ua.shape)
    ub = ub + rng.normal(0, noise_px, ub.shape)
    n_out = int(outliers * n)
    ub[:n_out] = rng.uniform([0, 0], [4000, 3000], (n_out, 2))  # wrong correspondences
    order = rng.permutation(n)  # b's keypoints in another order than a's
    kb = np.empty_like(ub)
    kb[order] = ub
    fa = Features(0, ua, np.zeros((n, 1), np.float32), np.full(n, 8.0))
    fb = Features(1, kb, np.zeros((n, 1), np.float32), np.full(n, 8.0))
    matches = np.column_stack([np.arange(n), order])
    truth_inlier = np.arange(n) >= n_out
    return fa, fb, matches, cam, R, t / np.linalg.norm(t), truth_inlier


def test_verify_pair_recovers_known_relative_pose() -> None:
    fa, fb, matches, cam, R_true, t_true, truth = synthetic_pair()
    pm = verify_pair(fa, fb, matches, cam, threshold_px=1.0, scale=0.5)
    assert isinstance(pm, PairMatches) and pm.ok, pm.reason
    assert pm.frames == (0, 1)
    assert rotation_angle_deg(pm.R.T @ R_true) < 0.5
    assert angle_deg(pm.t, t_true) < 0.5
    assert abs(np.linalg.norm(pm.t) - 1.0) < 1e-9
    inl = set(map(tuple, pm.inliers.tolist()))
    true_set = set(map(tuple, matches[truth].tolist()))
    assert len(inl & true_set) >= 0.9 * len(true_set)  # recall
    assert len(inl - true_set) <= 0.02 * len(inl)  # precision
    assert pm.n_putative == len(matches)
    assert pm.inlier_ratio == pytest.approx(len(inl) / len(matches))
    assert 5.0 < pm.median_parallax_deg < 20.0
    # E is the essential matrix of (R, t): x_b^T E x_a = 0 on the inliers' rays.
    ra = cam.pixel_rays(fa.keypoints[pm.inliers[:, 0]])
    rb = cam.pixel_rays(fb.keypoints[pm.inliers[:, 1]])
    assert np.median(sampson_distance(pm.E, ra, rb)) * cam.fx * 0.5 < 0.5
    tx = np.array([[0, -pm.t[2], pm.t[1]], [pm.t[2], 0, -pm.t[0]], [-pm.t[1], pm.t[0], 0]])
    E_rt = tx @ pm.R
    assert np.allclose(E_rt / np.linalg.norm(E_rt), pm.E / np.linalg.norm(pm.E) * np.sign(
        np.sum(E_rt * pm.E)), atol=1e-6)


def test_verify_pair_rejects_too_few_or_random_matches() -> None:
    fa, fb, matches, cam, *_ = synthetic_pair(n=400)
    few = verify_pair(fa, fb, matches[-30:], cam, scale=0.5, min_inliers=50)
    assert not few.ok and "putative" in few.reason and few.n_inliers == 0
    rng = np.random.default_rng(3)
    random = np.column_stack([rng.permutation(len(matches)), rng.permutation(len(matches))])
    bad = verify_pair(fa, fb, random, cam, scale=0.5, min_inliers=50)
    assert not bad.ok and bad.n_inliers < 50 and "fewer than 50" in bad.reason


# --------------------------------------------------------------------------
# Tracks
# --------------------------------------------------------------------------
def pm(a: int, b: int, inliers: list[tuple[int, int]], ok: bool = True) -> PairMatches:
    return PairMatches(frames=(a, b), inliers=np.array(inliers, dtype=np.int64).reshape(-1, 2), ok=ok)


def test_build_tracks_union_find_and_consistency() -> None:
    pairs = {
        (10, 11): pm(10, 11, [(0, 0), (1, 1), (2, 2), (5, 7)]),
        (11, 12): pm(11, 12, [(0, 3), (1, 4), (2, 5)]),
        # 10:6 -> 12:5 joins 10:2 and 10:6 through 11:2 - 12:5: inconsistent.
        (10, 12): pm(10, 12, [(0, 3), (6, 5)]),
        # A failed pair contributes nothing.
        (9, 12): pm(9, 12, [(0, 4)], ok=False),
    }
    tr = build_tracks([9, 10, 11, 12], pairs)
    assert isinstance(tr, Tracks) and tr.frames == [9, 10, 11, 12]
    rows = {tuple(r) for r in tr.index.tolist()}
    assert rows == {(-1, 0, 0, 3), (-1, 1, 1, 4), (-1, 5, 7, -1)}
    assert tr.n_inconsistent == 1
    assert tr.lengths.tolist() == [3, 3, 2]  # longest first
    assert tr.column(12).tolist() == [3, 4, -1]
    assert len(tr.with_length(3)) == 2
    assert len(build_tracks([9, 10, 11, 12], pairs, min_length=3)) == 2
    feats = {f: Features(f, np.arange(20, dtype=float).reshape(10, 2) + f, np.zeros((10, 1)),
                         np.ones(10)) for f in (9, 10, 11, 12)}
    track, frame, uv = tr.observations(feats, scale=0.5)
    assert len(track) == 8
    k = np.flatnonzero((track == 0) & (frame == 12))[0]
    assert np.allclose(uv[k], (feats[12].keypoints[3] + 0.5) * 0.5 - 0.5)
    assert len(build_tracks([1, 2], {})) == 0
    with pytest.raises(ValueError):
        build_tracks([10, 11], pairs)


# --------------------------------------------------------------------------
# Feature store
# --------------------------------------------------------------------------
def test_feature_store_computes_each_frame_once(tmp_path: Path) -> None:
    frames = write_crops(tmp_path, 5)
    cam = CameraModel(640, 480, 600.0, 600.0, 319.5, 239.5)
    counter = CountingMatcher(OrbMatcher(OrbParams(max_features=800)))
    store = FeatureStore(counter, MatchingConfig(downsample=0.5, min_width=0))
    tr1, pairs1, timings = match_window(store, counter, frames[0:3], cam, 1.0, min_inliers=20)
    tr2, _, _ = match_window(store, counter, frames[1:4], cam, 1.0, min_inliers=20)
    assert sorted(counter.calls) == [0, 1, 2, 3]
    assert store.extract_calls == 4
    assert list(pairs1) == [(0, 1), (0, 2), (1, 2)]
    assert all(p.ok for p in pairs1.values()), [p.reason for p in pairs1.values()]
    assert len(tr1.with_length(3)) > 50 and len(tr2.with_length(3)) > 50
    assert {"features_s", "match_s", "verify_s", "tracks_s", "total_s"} <= set(timings)
    assert store.get(frames[1]) is store.get(frames[1])
    assert store.scales_of(1) == (0.5, 0.5) and store.scale_of(1) == 0.5
    # Anchor frames: up to 5 frames per window (10 pairs).
    _, pairs5, _ = match_window(store, counter, frames, cam, 1.0, min_inliers=20)
    assert len(pairs5) == 10 and store.extract_calls == 5
    # Dropping releases a frame; asking again recomputes it.
    store.drop(1)
    assert 1 not in store and 2 in store
    store.get(frames[1])
    assert store.extract_calls == 6
    assert store.drop_before(3) == [0, 1, 2] and store.cached() == [3, 4]
    assert store.keep_only([4]) == [3] and len(store) == 1
    with pytest.raises(ValueError):
        match_window(store, counter, frames[:1], cam)
    with pytest.raises(ValueError):
        match_window(store, counter, [frames[0], frames[0]], cam)


def test_feature_store_is_thread_safe(tmp_path: Path) -> None:
    frames = write_crops(tmp_path, 3)
    counter = CountingMatcher(SiftMatcher(SiftParams(max_features=300)), 0.1)
    store = FeatureStore(counter, MatchingConfig(downsample=0.5, min_width=0))
    results: list[Features] = []
    errors: list[BaseException] = []

    def worker(i: int) -> None:
        try:
            results.append(store.get(frames[i % 3]))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sorted(counter.calls) == [0, 1, 2]
    for f in range(3):
        same = [r for r in results if r.frame == f]
        assert len(same) == 4 and all(r is same[0] for r in same)


class BlobMatcher:
    """Intensity-weighted centroids of bright blobs: exact sub-pixel positions."""

    def extract(self, frame: int, gray: np.ndarray, scale: float) -> Features:
        g = gray.astype(np.float64)
        n, labels = cv2.connectedComponents((gray > 40).astype(np.uint8))
        vv, uu = np.mgrid[: gray.shape[0], : gray.shape[1]]
        pts = []
        for k in range(1, n):
            m = labels == k
            wgt = g[m] - 20.0
            pts.append([np.sum(uu[m] * wgt) / wgt.sum(), np.sum(vv[m] * wgt) / wgt.sum()])
        uv = (np.array(pts) + 0.5) / scale - 0.5
        return Features(frame, uv, np.zeros((len(uv), 1), np.float32), np.ones(len(uv)))

    def match(self, a: Features, b: Features) -> np.ndarray:
        return np.zeros((0, 2), dtype=np.int64)


@pytest.mark.parametrize(
    ("suffix", "downsample"),
    [(".jpg", 0.25), (".jpg", 0.3), (".png", 0.3), (".jpg", 0.5)],
)
def test_feature_store_keypoints_exact_in_full_resolution(
    tmp_path: Path, suffix: str, downsample: float
) -> None:
    """A 1000 x 563 frame (height not a multiple of 2 or 4): at 0.25 libjpeg decodes
    563 / 4 -> 141 rows of exactly 4 pixels; at 0.3 it decodes at 1/2 and resizes.
    Blob centres must come back at their full-resolution positions."""
    w, h = 1000, 563
    vv, uu = np.mgrid[:h, :w]
    rng = np.random.default_rng(0)
    # Bottom row 25 px from the edge: where a vertical-scale error is largest.
    gu, gv = np.meshgrid(np.linspace(60, w - 60, 7), np.linspace(45, h - 25, 5))
    centres = np.column_stack([gu.ravel(), gv.ravel()])
    centres[:-7] += rng.uniform(-8, 8, (28, 2))
    img = np.full((h, w), 20.0)
    for cu, cv_ in centres:
        img += 200.0 * np.exp(-((uu - cu) ** 2 + (vv - cv_) ** 2) / (2 * 7.0**2))
    img8 = np.clip(img, 0, 255).astype(np.uint8)
    path = tmp_path / f"blobs{suffix}"
    if suffix == ".jpg":
        cv2.imwrite(str(path), img8, [cv2.IMWRITE_JPEG_QUALITY, 100])
    else:
        cv2.imwrite(str(path), img8)
    frame = Frame(path=path, name=path.name, width=w, height=h, index=0)
    store = FeatureStore(BlobMatcher(), MatchingConfig(downsample=downsample, min_width=0))
    feats = store.get(frame)
    dist, _ = cKDTree(centres).query(feats.keypoints)
    assert len(feats.keypoints) == len(centres)
    # A scale error of 1/563 (h / H instead of the decoder's exact 1/4) would move the
    # bottom row by about 1 pixel.
    assert np.median(dist) < 0.15 and np.max(dist) < 0.35, (store.scales_of(0), dist)
    assert feats.colors is not None and feats.colors.shape == (len(feats.keypoints), 3)
    assert np.all(feats.colors[:, 0] > 100)  # sampled on the bright blobs
    # A frame that only needs a PnP pose can be matched narrower (``max_width``); its
    # keypoints are still full-resolution pixels, and a cached frame stays as it is.
    capped = FeatureStore(BlobMatcher(), MatchingConfig(downsample=downsample, min_width=0))
    cap = store.matching_width(frame) - 40
    small = capped.get(frame, max_width=cap)
    assert capped.scale_of(0) == pytest.approx(cap / w, rel=0.01) and store.scale_of(0) > capped.scale_of(0)
    dist, _ = cKDTree(centres).query(small.keypoints)
    assert len(small.keypoints) == len(centres) and np.max(dist) < 0.35 * store.scale_of(0) / capped.scale_of(0)
    assert capped.get(frame) is small and store.get(frame, max_width=cap) is feats


# --------------------------------------------------------------------------
# Real drone data
# --------------------------------------------------------------------------
REAL = {
    # site: (first of three consecutive frames, least number of length-3 tracks).
    # Brighton's frames overlap by ~63 % along track, so all three see only ~26 % of
    # the middle frame; Toledo's overlap by ~89 %.
    "brighton_beach": (12, 10),  # DJI_0030-0032
    "toledo": (0, 100),  # DJI_0061-0063
}


def real_frames(site: str, start: int, n: int = 3) -> tuple[list[Frame], CameraModel]:
    folder = DATA / site / "images"
    if not folder.is_dir():
        pytest.skip(f"real drone data not found at {folder} (see ../shared/data/README.md)")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".jpg")[start : start + n]
    frames = [read_frame(p) for p in paths]
    for i, f in enumerate(frames):
        f.index = start + i
    return frames, resolve_camera(frames[0], None)


_WINDOWS: dict[tuple[str, str, int], tuple] = {}


def real_window(site: str, name: str, start: int | None = None) -> tuple:
    """(frames, camera, store, tracks, pairs) of three consecutive frames, cached."""
    start = REAL[site][0] if start is None else start
    key = (site, name, start)
    if key not in _WINDOWS:
        frames, cam = real_frames(site, start)
        cls, params = MATCHERS[name]
        m = cls(params())
        store = FeatureStore(m, MatchingConfig(downsample=DS, min_width=0))
        tracks, pairs, _ = match_window(store, m, frames, cam, threshold_px=1.0)
        _WINDOWS[key] = (frames, cam, store, tracks, pairs)
    return _WINDOWS[key]


@pytest.mark.parametrize("name", ["orb", "sift"])
@pytest.mark.parametrize("site", list(REAL))
def test_real_features_count_and_spread(site: str, name: str) -> None:
    frames, _, store, *_ = real_window(site, name)
    fair = 4000 / 64
    for f in frames:
        feats = store.get(f)
        n = len(feats.keypoints)
        assert 3000 <= n <= 4000  # max_features respected (and mostly used)
        assert feats.descriptors.shape[0] == n and feats.scales.shape == (n,)
        assert feats.binary == (name == "orb")
        kp = feats.keypoints
        assert kp[:, 0].min() >= -0.5 and kp[:, 0].max() <= f.width - 0.5
        assert kp[:, 1].min() >= -0.5 and kp[:, 1].max() <= f.height - 0.5
        counts = cell_counts(kp, f.width, f.height, 8)
        assert counts.max() <= 2.0 * fair, counts  # no cell holds over twice its share
        # Nearly every cell of the frame is covered (a few may be featureless).
        assert (counts >= 0.3 * fair).sum() >= 56, counts
        assert feats.colors is not None and feats.colors.dtype == np.uint8
        assert feats.colors.std() > 5.0
    # For contrast, OpenCV's detector alone covers fewer cells (ORB: it crowds busy ones).
    gray = cv2.cvtColor(cv2.imread(str(frames[1].path), cv2.IMREAD_REDUCED_COLOR_4),
                        cv2.COLOR_BGR2GRAY)
    plain = cv2.ORB_create(4000) if name == "orb" else cv2.SIFT_create(4000)
    plain_counts = cell_counts(cv2.KeyPoint_convert(plain.detect(gray, None)),
                               gray.shape[1], gray.shape[0], 8)
    ours = cell_counts(store.get(frames[1]).keypoints, frames[1].width, frames[1].height, 8)
    assert (ours >= 0.3 * fair).sum() >= (plain_counts >= 0.3 * fair).sum()
    if name == "orb":
        assert plain_counts.max() > 2.5 * fair


def quadrant_shares(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    right = uv[:, 0] >= width / 2
    low = uv[:, 1] >= height / 2
    return np.array([np.mean(~right & ~low), np.mean(right & ~low),
                     np.mean(~right & low), np.mean(right & low)])


@pytest.mark.parametrize("name", ["orb", "sift"])
@pytest.mark.parametrize("site", list(REAL))
def test_real_window_inliers_cover_frame_and_tracks(site: str, name: str) -> None:
    frames, cam, store, tracks, pairs = real_window(site, name)
    ids = [f.index for f in frames]
    assert list(pairs) == [(ids[0], ids[1]), (ids[0], ids[2]), (ids[1], ids[2])]
    mid = ids[1]
    mid_kp = []
    for a, b in [(ids[0], ids[1]), (ids[1], ids[2])]:
        p = pairs[(a, b)]
        assert p.ok, p.reason
        assert p.n_inliers >= 200, (a, b, p.n_inliers)
        assert p.inlier_ratio >= 0.5
        # Nadir camera flying level: the baseline is horizontal, the rotation small.
        assert abs(p.t[2]) < 0.25, p.t
        assert rotation_angle_deg(p.R) < 10.0
        col = 1 if a != mid else 0
        mid_kp.append(store.get(frames[1]).keypoints[p.inliers[:, col]])
        # Inliers index real keypoints and are one-to-one.
        assert len(np.unique(p.inliers[:, 0])) == p.n_inliers
        assert len(np.unique(p.inliers[:, 1])) == p.n_inliers
    shares = quadrant_shares(np.vstack(mid_kp), cam.width, cam.height)
    assert np.all(shares >= 0.1), shares  # tie-points cover all four quadrants
    # Tracks over the three frames.
    assert tracks.frames == ids
    long = tracks.with_length(3)
    assert len(long) >= REAL[site][1], len(long)
    for row in long.index[:200]:
        # Every length-3 track is held together by at least two verified matches.
        links = 0
        for (a, b), p in pairs.items():
            ia, ib = row[ids.index(a)], row[ids.index(b)]
            links += bool(np.any((p.inliers[:, 0] == ia) & (p.inliers[:, 1] == ib)))
        assert links >= 2
    for j in range(3):  # one keypoint per frame per track, no keypoint in two tracks
        col = tracks.index[:, j]
        col = col[col >= 0]
        assert len(np.unique(col)) == len(col)


@pytest.mark.parametrize("site", list(REAL))
def test_real_orb_and_sift_agree_on_relative_pose(site: str) -> None:
    """Independent features, same geometry: both matchers' poses agree."""
    orb = real_window(site, "orb")[4]
    sift = real_window(site, "sift")[4]
    for key in orb:
        if orb[key].ok and sift[key].ok and min(orb[key].n_inliers, sift[key].n_inliers) >= 200:
            assert angle_deg(orb[key].t, sift[key].t) < 3.0, key
            assert rotation_angle_deg(orb[key].R.T @ sift[key].R) < 2.0, key


def test_forest_canopy_sift() -> None:
    """Brighton's first strip (DJI_0018-0020) is mostly tree canopy: SIFT still verifies
    every consecutive pair with a horizontal baseline."""
    pairs = real_window("brighton_beach", "sift", start=0)[4]
    for a, b in [(0, 1), (1, 2)]:
        p = pairs[(a, b)]
        assert p.ok and p.n_inliers >= 100, (a, b, p.n_inliers)
        assert abs(p.t[2]) < 0.25


# --------------------------------------------------------------------------
# Simulated flight (exact ground truth; needs zedmap_gis.simulate)
# --------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["orb", "sift"])
def test_simulated_frames_recover_true_relative_poses(name: str, tmp_path_factory) -> None:
    simulate_mod = pytest.importorskip("zedmap_gis.simulate")
    out = tmp_path_factory.getbasetemp() / "sim_matching"
    if not (out / "truth" / "poses.json").is_file():
        simulate_mod.simulate(out, simulate_mod.SimParams(
            frames=3, strips=1, width=800, height=600, seed=4,
            write_depth=False, write_truth_rasters=False))
    truth = {f["name"]: f for f in json.loads((out / "truth" / "poses.json").read_text())["frames"]}
    frames = [read_frame(p) for p in sorted((out / "images").glob("*.JPG"))]
    for i, f in enumerate(frames):
        f.index = i
    camera = read_camera_file(out / "camera.json")  # true intrinsics, with distortion
    cls, params = MATCHERS[name]
    m = cls(params())  # the pipeline's defaults: half resolution
    store = FeatureStore(m, MatchingConfig())
    tracks, pairs, _ = match_window(store, m, frames, camera, threshold_px=1.0)
    for (a, b), p in pairs.items():
        ta, tb = truth[frames[a].name], truth[frames[b].name]
        Ra, Ca, Rb, Cb = (np.asarray(ta["R"]), np.asarray(ta["C"]),
                          np.asarray(tb["R"]), np.asarray(tb["C"]))
        assert p.ok and p.n_inliers >= 300, (a, b, p.reason, p.n_inliers)
        R_true, t_true = Rb @ Ra.T, Rb @ (Ca - Cb) / np.linalg.norm(Ca - Cb)
        # Two views of nearly flat ground leave the rotation weakly determined
        # (tenths of a degree); the window's bundle adjustment pins it down.
        assert rotation_angle_deg(p.R.T @ R_true) < 1.0
        assert angle_deg(p.t, t_true) < 2.0
        # The inliers fit the *true* epipolar geometry to a fraction of a pixel.
        tx = np.array([[0, -t_true[2], t_true[1]], [t_true[2], 0, -t_true[0]],
                       [-t_true[1], t_true[0], 0]])
        err = sampson_distance(tx @ R_true, camera.pixel_rays(store.get(frames[a]).keypoints[
            p.inliers[:, 0]]), camera.pixel_rays(store.get(frames[b]).keypoints[p.inliers[:, 1]]))
        assert np.median(err) * camera.fx * 0.5 < (0.5 if name == "orb" else 0.15)
    assert len(tracks.with_length(3)) >= 300


def test_camera_is_rescaled_to_frame_size(tmp_path: Path) -> None:
    frames = write_crops(tmp_path, 2)
    m = OrbMatcher(OrbParams(max_features=600))
    store = FeatureStore(m, MatchingConfig())
    cam_big = CameraModel(1280, 960, 1200.0, 1200.0, 639.5, 479.5)
    _, pairs, _ = match_window(store, m, frames, cam_big, 1.0, min_inliers=20)
    assert pairs[(0, 1)].ok
    with pytest.raises(ValueError):
        match_window(store, m, frames, dataclasses.replace(cam_big, height=500), 1.0)


def test_matching_width_is_clamped_between_min_and_max_width(tmp_path: Path) -> None:
    """The paper halves ~2000 px frames; a small frame is not halved below ``min_width``, a large
    one not matched wider than ``max_width`` (pixels)."""
    from zedmap_gis.model import Frame

    def width(frame_w: int, **kw: float) -> int:
        store = FeatureStore(OrbMatcher(OrbParams()), MatchingConfig(**kw))
        frame = Frame(path=tmp_path / "x.jpg", name="x.jpg", width=frame_w, height=frame_w * 3 // 4, index=0)
        return store.matching_width(frame)

    assert width(4000) == 1024                      # 0.5 x 4000 = 2000, capped at 1024
    assert width(1800) == 900                       # the paper's plain half
    assert width(1800, min_width=1024) == 1024      # 900 raised to the floor
    assert width(800, min_width=1024) == 800        # never wider than the frame itself
    assert width(4000, max_width=0) == 2000
