"""Diffusion depth backends (marigold-dc, murre, unguided) on tiny random models.

The models are built from config with random weights (no download, no real
depth prior): these tests check the machinery (plugin registration, offline
weights loading, devices, determinism, metric output, guidance), not depth
quality. The network is blocked for the whole module.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before huggingface_hub is imported

import dataclasses
import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the diffusion backends need torch (extra 'diffusion')")
pytest.importorskip("diffusers", reason="the diffusion backends need diffusers (extra 'diffusion')")

from zedmap_plugins.depth.diffusion import device as devmod  # noqa: E402
from zedmap_plugins.depth.diffusion.anchors import fill_and_distance, rescale_uv  # noqa: E402
from zedmap_plugins.depth.diffusion.backend import RawPrediction  # noqa: E402
from zedmap_plugins.depth.diffusion.fit import (  # noqa: E402
    anchor_residual,
    robust_affine_fit,
    sample_bilinear,
)
from zedmap_plugins.depth.diffusion.marigold_dc import MarigoldDCDepth  # noqa: E402
from zedmap_plugins.depth.diffusion.params import (  # noqa: E402
    MARIGOLD_REPO,
    MarigoldDCParams,
    MurreParams,
    UnguidedParams,
)
from zedmap_plugins.depth.diffusion.synthetic import Scene, synthetic_request  # noqa: E402
from zedmap_plugins.depth.diffusion.tiny import build_tiny_components, save_tiny_weights  # noqa: E402
from zedmap_plugins.depth.diffusion.unguided import UnguidedDepth  # noqa: E402

from zedmap_gis.config import DepthConfig, build_dataclass  # noqa: E402
from zedmap_gis.errors import ConfigError, WeightsError, ZedmapError  # noqa: E402
from zedmap_gis.plugins import load_registry  # noqa: E402
from zedmap_gis.stages import DepthParams, StageContext  # noqa: E402

BACKENDS = {
    "marigold-dc": (MarigoldDCParams, "marigold"),
    "unguided": (UnguidedParams, "marigold"),
    "murre": (MurreParams, "murre"),
}
FAST = {"steps": 4, "ensemble": 3}  # enough for spread and ensembling, quick on 2 cores


@pytest.fixture(autouse=True)
def _no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any attempt to open a network connection fails the test."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("the diffusion backends tried to use the network")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """One intra-op thread: tiny models gain nothing from more, and on a loaded
    two-core machine OpenMP thread contention makes run times erratic."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def weights_dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tiny_weights")
    return {
        "marigold": save_tiny_weights(root / "marigold", "marigold", seed=0),
        "murre": save_tiny_weights(root / "murre", "murre", seed=0),
    }


@pytest.fixture(scope="module")
def registry():
    return load_registry()


def make_backend(registry, name: str, weights: dict[str, Path], **overrides):
    """A backend created the way the runner does: registry + params dataclass + factory."""
    params_cls, flavour = BACKENDS[name]
    params = params_cls(depth_weights=str(weights[flavour]), **overrides)
    context = StageContext(out_dir=Path("."))
    return registry.create("depth_model", name, params, context)


# --------------------------------------------------------------------------
# Registration
# --------------------------------------------------------------------------
def test_listing_the_plugin_imports_neither_torch_nor_diffusers() -> None:
    code = (
        "import sys, json\n"
        "from zedmap_plugins.depth import diffusion_plugin as m\n"
        "impls = m.zedmap_gis_depth_models()\n"
        "from zedmap_gis.plugins import load_registry\n"
        "names = load_registry().names('depth_model')\n"
        "print(json.dumps({'names': names, 'impls': [[i.name, i.factory, list(i.requires),"
        " i.extra, i.params.__name__] for i in impls],"
        " 'torch': 'torch' in sys.modules, 'diffusers': 'diffusers' in sys.modules}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert not got["torch"] and not got["diffusers"]
    assert {"marigold-dc", "murre", "unguided"} <= set(got["names"])  # entry point is live
    by_name = {i[0]: i for i in got["impls"]}
    assert by_name["marigold-dc"][1] == "zedmap_plugins.depth.diffusion.marigold_dc:MarigoldDCDepth"
    assert by_name["murre"][1] == "zedmap_plugins.depth.diffusion.murre:MurreDepth"
    assert by_name["unguided"][1] == "zedmap_plugins.depth.diffusion.unguided:UnguidedDepth"
    for impl in got["impls"]:
        assert impl[2] == ["torch", "diffusers"] and impl[3] == "diffusion"


def test_params_derive_from_depth_params_and_validate_like_config() -> None:
    for cls in (MarigoldDCParams, MurreParams, UnguidedParams):
        assert issubclass(cls, DepthParams)
        for f in dataclasses.fields(cls):
            assert f.default is not dataclasses.MISSING, f"{cls.__name__}.{f.name} has no default"
    assert MarigoldDCParams().depth_weights == MARIGOLD_REPO == "prs-eth/marigold-depth-v1-0"
    assert MarigoldDCParams().allow_download is False
    assert (MarigoldDCParams().steps, MarigoldDCParams().ensemble, DepthConfig().width) == (
        10,
        5,
        1024,
    )
    assert not hasattr(MarigoldDCParams(), "width")  # the processing width is the core's [depth]
    p = build_dataclass(MarigoldDCParams, {"steps": "12", "lr_latent": 0.1}, "depth_model")
    assert p.steps == 12 and p.lr_latent == 0.1
    with pytest.raises(ConfigError, match="valid keys"):
        build_dataclass(MurreParams, {"stepz": 3}, "depth_model")


def test_bad_parameter_values_are_config_errors(weights_dirs) -> None:
    with pytest.raises(ConfigError, match="ensemble"):
        MarigoldDCDepth(MarigoldDCParams(ensemble=0))
    from zedmap_plugins.depth.diffusion.murre import MurreDepth

    with pytest.raises(ConfigError, match="distance_norm"):
        MurreDepth(MurreParams(distance_norm="sideways"))


# --------------------------------------------------------------------------
# End to end on the CPU
# --------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_each_backend_runs_end_to_end_on_cpu(registry, weights_dirs, name: str) -> None:
    request, _ = synthetic_request(64, 48, seed=3)
    backend = make_backend(registry, name, weights_dirs, **FAST)
    dm = backend.predict(request)

    ref = request.reference
    assert dm.backend == name
    assert dm.depth.shape == (48, 64) and dm.depth.dtype == np.float32
    assert dm.confidence.shape == (48, 64) and dm.confidence.dtype == np.float32
    assert np.all((dm.confidence >= 0) & (dm.confidence <= 1))
    assert np.all(dm.confidence[~np.isfinite(dm.depth)] == 0)
    assert dm.camera == ref.camera and dm.pose is ref.pose and dm.frame == ref.frame
    assert dm.valid_fraction() > 0.9
    # metric: the depth lives in the anchors' range (48-64 m here), not in [0, 1]
    z = request.anchors.depth
    d = dm.depth[np.isfinite(dm.depth)]
    assert z.min() - 10 < np.median(d) < z.max() + 10
    # residual reported in info is the one measured on the returned map
    measured = anchor_residual(dm.depth, request.anchors.uv, z)
    assert dm.info["anchor_residual_after_m"] == pytest.approx(measured, rel=1e-4)
    assert np.isfinite(dm.info["anchor_residual_before_m"])
    assert dm.info["device"] == "cpu" and dm.info["weights"] == str(weights_dirs[BACKENDS[name][1]])
    assert dm.info["seconds"] > 0 and dm.info["seconds_load"] > 0  # first call loads the weights
    assert dm.info["anchors_used"] == len(z)
    if name != "marigold-dc":
        assert dm.info["fit"]["inliers"] >= 2


def test_output_is_at_the_request_resolution_for_any_size(weights_dirs) -> None:
    """Sizes that are not multiples of 8 and a diffusion resolution below the image's."""
    request, _ = synthetic_request(70, 45, seed=2)
    comps = build_tiny_components("marigold")
    # longer side 70 -> 72 (a multiple of 8), or 32 as asked; the shorter side follows
    for side, expected in ((0, [72, 46]), (32, [32, 20])):
        dm = MarigoldDCDepth(MarigoldDCParams(steps=2, ensemble=1, processing_resolution=side), None, comps).predict(
            request
        )
        assert dm.depth.shape == (45, 70)
        assert dm.info["processing_size"] == expected


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_same_seed_same_output(registry, weights_dirs, name: str) -> None:
    request, _ = synthetic_request(64, 48, seed=4)
    backend = make_backend(registry, name, weights_dirs, **FAST)
    a = backend.predict(request)
    b = make_backend(registry, name, weights_dirs, **FAST).predict(request)  # fresh instance
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    other = dataclasses.replace(request, seed=request.seed + 1)
    c = backend.predict(other)
    assert not np.allclose(np.nan_to_num(a.depth), np.nan_to_num(c.depth))


def test_batching_the_ensemble_does_not_change_the_result() -> None:
    from zedmap_plugins.depth.diffusion.murre import MurreDepth

    request, _ = synthetic_request(64, 48, seed=5)
    comps = build_tiny_components("murre")
    one = MurreDepth(MurreParams(batch_size=1, **FAST), None, comps).predict(request)
    all_ = MurreDepth(MurreParams(batch_size=3, **FAST), None, comps).predict(request)
    np.testing.assert_allclose(one.depth, all_.depth, rtol=1e-5, atol=1e-4)


# --------------------------------------------------------------------------
# Guidance
# --------------------------------------------------------------------------
TILTED_PLANE = Scene(gx=0.15, gy=-0.10, box=None)  # ground rising 15 % east, 10 % south


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_guidance_lowers_the_anchor_residual_against_unguided(seed: int) -> None:
    """Same tiny model, seed, steps and ensemble: Marigold-DC fits the anchors better.

    The scene is a tilted plane (54-68 m deep), which no affine map of the
    random model's relative depth can follow; the guidance has to shape the
    map itself. A random model has no depth prior to start from, so it gets
    50 steps (Marigold-DC's own default) instead of the paper's 10 that a
    trained Marigold needs.
    """
    request, _ = synthetic_request(64, 48, seed=seed, scene=TILTED_PLANE)
    comps = build_tiny_components("marigold", seed)
    settings = {"steps": 50, "ensemble": 1}
    guided = MarigoldDCDepth(MarigoldDCParams(**settings), None, comps).predict(request)
    plain = UnguidedDepth(UnguidedParams(**settings), None, comps).predict(request)
    r_guided = anchor_residual(guided.depth, request.anchors.uv, request.anchors.depth)
    r_plain = anchor_residual(plain.depth, request.anchors.uv, request.anchors.depth)
    assert r_guided < 0.75 * r_plain, (r_guided, r_plain)
    assert r_guided < 0.6 * guided.info["anchor_residual_before_m"]


def test_guidance_resists_outlier_anchors() -> None:
    """8 % gross outliers (10-40 m, like mismatched tie-points): the robust range and
    the residual gate keep Marigold-DC on the inliers, Marigold-DC's original
    min/max range and ungated loss are pulled off them."""
    request, _ = synthetic_request(64, 48, seed=0, scene=TILTED_PLANE, outliers=0.08)
    comps = build_tiny_components("marigold", 0)
    settings = {"steps": 50, "ensemble": 1}
    robust = MarigoldDCDepth(MarigoldDCParams(**settings), None, comps).predict(request)
    original = MarigoldDCDepth(
        MarigoldDCParams(outlier_gate=0.0, range_percentile=0.0, **settings), None, comps
    ).predict(request)
    uv, z = request.anchors.uv, request.anchors.depth
    assert anchor_residual(robust.depth, uv, z) < 0.7 * anchor_residual(original.depth, uv, z)
    assert robust.info["anchors_gated_last_step"][0] >= 3  # of the 5 outliers
    assert original.info["anchors_gated_last_step"] == [0]


def test_guidance_is_what_fits_the_anchors() -> None:
    """With zero learning rates the same loop leaves the prediction where it started."""
    request, _ = synthetic_request(64, 48, seed=0, scene=TILTED_PLANE)
    comps = build_tiny_components("marigold", 0)
    base = {"steps": 30, "ensemble": 1}
    on = MarigoldDCDepth(MarigoldDCParams(**base), None, comps).predict(request)
    off = MarigoldDCDepth(MarigoldDCParams(lr_latent=0.0, lr_affine=0.0, **base), None, comps).predict(request)
    assert on.info["anchor_residual_after_m"] < 0.7 * off.info["anchor_residual_after_m"]


# --------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------
def _assert_one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text
    return text


def test_missing_hub_weights_give_one_line_error_naming_model_and_cache(tmp_path: Path) -> None:
    backend = MarigoldDCDepth(MarigoldDCParams(hf_cache=str(tmp_path / "hub")))
    request, _ = synthetic_request(32, 24, seed=0)
    with pytest.raises(WeightsError) as info:
        backend.predict(request)
    text = _assert_one_line(info.value)
    assert "prs-eth/marigold-depth-v1-0" in text and str(tmp_path / "hub") in text
    assert "allow_download" in text


@pytest.mark.filterwarnings("ignore:The `local_dir_use_symlinks` argument is deprecated")
def test_repo_id_is_found_in_the_hugging_face_cache(tmp_path: Path) -> None:
    """A repository id resolves offline against a hub cache (``models--owner--name`` layout)."""
    import shutil

    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hub" / "models--zedmap-test--tiny-marigold"
    save_tiny_weights(tmp_path / "files", "marigold", seed=2)
    shutil.copytree(tmp_path / "files", repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    params = UnguidedParams(
        depth_weights="zedmap-test/tiny-marigold", hf_cache=str(tmp_path / "hub"), **FAST
    )
    request, _ = synthetic_request(32, 24, seed=0)
    dm = UnguidedDepth(params).predict(request)
    assert dm.info["weights"] == "zedmap-test/tiny-marigold" and np.isfinite(dm.depth).all()


def test_missing_or_incomplete_weights_directory(tmp_path: Path) -> None:
    request, _ = synthetic_request(32, 24, seed=0)
    missing = tmp_path / "nowhere" / "marigold"
    with pytest.raises(WeightsError) as info:
        UnguidedDepth(UnguidedParams(depth_weights=str(missing))).predict(request)
    assert str(missing) in _assert_one_line(info.value)
    (tmp_path / "half" / "unet").mkdir(parents=True)
    with pytest.raises(WeightsError) as info:
        UnguidedDepth(UnguidedParams(depth_weights=str(tmp_path / "half"))).predict(request)
    text = _assert_one_line(info.value)
    assert "vae/" in text and "scheduler/" in text and str(tmp_path / "half") in text


def test_murre_needs_a_local_13_channel_checkpoint(weights_dirs) -> None:
    from zedmap_plugins.depth.diffusion.murre import MurreDepth

    request, _ = synthetic_request(32, 24, seed=0)
    with pytest.raises(WeightsError) as info:
        MurreDepth(MurreParams()).predict(request)  # no depth_weights configured
    assert "depth_weights" in _assert_one_line(info.value)
    with pytest.raises(WeightsError) as info:
        MurreDepth(MurreParams(depth_weights=str(weights_dirs["marigold"]))).predict(request)
    text = _assert_one_line(info.value)
    assert "8 input channels" in text and "13" in text


def test_weights_with_a_clip_text_encoder_load_offline(tmp_path: Path) -> None:
    """The layout of the real Marigold repositories: the empty embedding comes from CLIP."""
    directory = save_tiny_weights(tmp_path / "w", "marigold", seed=1, text_encoder=True)
    assert not (directory / "empty_text_embedding.safetensors").exists()
    request, _ = synthetic_request(32, 24, seed=0)
    dm = UnguidedDepth(UnguidedParams(depth_weights=str(directory), steps=2, ensemble=1)).predict(request)
    assert dm.depth.shape == (24, 32) and np.isfinite(dm.depth).all()


# --------------------------------------------------------------------------
# Devices
# --------------------------------------------------------------------------
def test_device_selection(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert devmod.resolve_device("auto").type == "cpu"
    with pytest.raises(ZedmapError) as info:
        devmod.resolve_device("cuda")
    assert "CUDA" in _assert_one_line(info.value)
    with pytest.raises(ZedmapError):
        devmod.choose_device("cuda")  # a request for CUDA without one is an error too
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert devmod.resolve_device("auto") == torch.device("cuda")
    assert devmod.choose_device("auto") == torch.device("cuda")  # detected
    assert devmod.choose_device("cpu") == torch.device("cpu")  # the request (depth.device) wins
    assert devmod.resolve_dtype("auto", torch.device("cuda")) == torch.float16
    assert devmod.resolve_dtype("auto", torch.device("cpu")) == torch.float32


def test_cuda_is_used_when_present_and_requested(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a GPU this checks the selection and the ``.to(device)`` calls only:
    the networks are not really moved (``Module.to`` is recorded, not run)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a, **k: None)
    moves: list[tuple[str, object]] = []

    def record(self, *args, **kwargs):
        moves.append((type(self).__name__, kwargs.get("device", kwargs.get("dtype", args[0] if args else None))))
        return self

    monkeypatch.setattr(torch.nn.Module, "to", record)
    comps = build_tiny_components("marigold")

    class Embedding:
        def to(self, device=None, dtype=None):
            moves.append(("embedding", device))
            return self

    comps.empty_text_embedding = Embedding()
    seen = {}

    def fake_run(self, request, anchors, comps_, device, seed):
        seen["device"] = device
        return RawPrediction(depth=np.full((24, 32), 50.0), spread=None)

    monkeypatch.setattr(MarigoldDCDepth, "run", fake_run)
    backend = MarigoldDCDepth(MarigoldDCParams(), None, comps)
    request, _ = synthetic_request(32, 24, seed=0)
    request = dataclasses.replace(request, device="cuda")
    dm = backend.predict(request)
    cuda = torch.device("cuda")
    assert seen["device"] == cuda and dm.info["device"] == "cuda"
    assert ("UNet2DConditionModel", cuda) in moves and ("AutoencoderKL", cuda) in moves
    assert ("embedding", cuda) in moves
    assert ("UNet2DConditionModel", torch.float16) in moves  # dtype auto -> float16 on CUDA


# --------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------
def test_too_few_anchors_give_an_empty_map_not_an_exception() -> None:
    """A cluster without anchors (failed bundle adjustment) must not stop a stream."""
    request, _ = synthetic_request(32, 24, n_anchors=2, seed=0)
    events = []
    context = StageContext(out_dir=Path("."), log=lambda event, **f: events.append((event, f)))
    backend = UnguidedDepth(UnguidedParams(), context, build_tiny_components("marigold"))
    dm = backend.predict(request)
    assert dm.depth.shape == (24, 32) and np.isnan(dm.depth).all()
    assert (dm.confidence == 0).all() and dm.info["status"] == "too_few_anchors"
    assert events and "2 usable anchors" in events[0][1]["message"]


@pytest.mark.parametrize("space", ["depth", "disparity"])
def test_robust_affine_fit_recovers_the_affine_despite_outliers(space: str) -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, 300)
    if space == "depth":
        z = 20.0 * x + 50.0
    else:
        z = 1.0 / (0.004 * x + 0.015)
    z = z + rng.normal(0, 0.05, len(z))
    bad = rng.choice(len(z), 90, replace=False)  # 30 % gross outliers
    z[bad] += rng.uniform(5, 30, len(bad))
    fit = robust_affine_fit(x, z, np.full(len(z), 0.05), space=space, threshold=0.3, seed=1)
    good = np.setdiff1d(np.arange(len(z)), bad)
    if space == "depth":
        assert fit.scale == pytest.approx(20.0, rel=0.01) and fit.shift == pytest.approx(50.0, abs=0.05)
    else:
        assert fit.scale == pytest.approx(0.004, rel=0.02) and fit.shift == pytest.approx(0.015, rel=0.01)
    assert fit.inliers[good].mean() > 0.95 and fit.inliers[bad].mean() < 0.05
    assert np.median(np.abs(fit.residuals[good])) < 0.06


def test_fill_and_distance_and_rescaling() -> None:
    sparse = np.full((5, 6), np.nan)
    sparse[1, 1] = 1.0
    sparse[3, 4] = 3.0
    filled, dist = fill_and_distance(sparse, k=1)
    assert filled[0, 0] == 1.0 and filled[4, 5] == 3.0 and np.isfinite(filled).all()
    assert dist[1, 1] == 0 and dist[3, 4] == 0 and dist[1, 3] == pytest.approx(2.0)
    uv = rescale_uv(np.array([[0.0, 0.0], [9.0, 4.0]]), (10, 5), (20, 10))
    np.testing.assert_allclose(uv, [[0.5, 0.5], [18.5, 8.5]])
    img = np.arange(12.0).reshape(3, 4)
    np.testing.assert_allclose(sample_bilinear(img, np.array([[1.5, 1.0], [3.0, 2.0]])), [5.5, 11.0])
