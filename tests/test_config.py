"""Config: TOML/YAML files, CLI overrides, validation errors, the saved resolved config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from zedmap_gis.config import load_config, parse_overrides
from zedmap_gis.errors import ConfigError, PluginError
from zedmap_gis.plugins import load_registry


@pytest.fixture(scope="module")
def registry():
    return load_registry()


def test_defaults_are_resolved(registry) -> None:
    cfg = load_config(registry, stop_after="ba")
    d = cfg.to_dict()
    assert d["clustering"]["min_overlap"] == 0.10
    assert d["matcher"]["name"] == "sift" and d["matcher"]["max_features"] == 4000
    assert d["matching"]["downsample"] == 0.5
    assert d["bundle_adjuster"]["name"] == "scipy" and d["bundle"]["anchor_frames"] == 4
    assert d["depth"]["width"] == 1024
    assert d["input"]["crs"] == "auto"


def test_toml_file_and_overrides(registry, tmp_path: Path) -> None:
    (tmp_path / "imgs").mkdir()
    p = tmp_path / "run.toml"
    p.write_text(
        '[input]\nimages = "imgs"\ncrs = "EPSG:32633"\n'
        "[clustering]\nmin_overlap = 0.2\n"
        '[matcher]\nname = "sift"\nmax_features = 2000\n'
        "[bundle]\ngnss_sigma_xy = 1\n"
    )
    cfg = load_config(registry, p, parse_overrides(["matcher.max_features=1500", "clustering.mode=triples"]),
                      stop_after="ba")
    assert cfg.input.images == str((tmp_path / "imgs").resolve())  # relative to the file
    assert cfg.matcher.name == "sift" and cfg.matcher.params.max_features == 1500
    assert cfg.clustering.min_overlap == 0.2 and cfg.clustering.mode == "triples"
    assert isinstance(cfg.bundle.gnss_sigma_xy, float)  # int coerced
    out = tmp_path / "used_config.json"
    cfg.save(out)
    saved = json.loads(out.read_text())
    assert saved["matcher"] == {"name": "sift", **{k: v for k, v in saved["matcher"].items() if k != "name"}}
    assert saved["matcher"]["ratio"] == 0.8  # defaults filled in


def test_yaml_file(registry, tmp_path: Path) -> None:
    p = tmp_path / "run.yaml"
    p.write_text("clustering:\n  min_overlap: 0.3\nmatcher:\n  name: orb\n  grid: 4\n")
    cfg = load_config(registry, p, stop_after="ba")
    assert cfg.clustering.min_overlap == 0.3 and cfg.matcher.params.grid == 4


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[clustering]\nmin_overlapp = 0.2\n", r"unknown key clustering\.min_overlapp \(valid keys: .*min_overlap"),
        ("[nonsense]\na = 1\n", "unknown config section 'nonsense'"),
        ("[matcher]\nmax_features = 'many'\n", r"matcher\.max_features: expected an integer"),
        ("[matcher]\nname = 'surf'\n", r"no matcher named 'surf' is installed \(installed: .*orb"),
        ("[clustering]\nmin_overlap = 1.5\n", "between 0 and 1"),
        ("[clustering]\nmode = 'random'\n", "auto, overlap or triples"),
        ("[clustering]\nmax_frames = 0\n", "max_frames must be at least 1"),
        ("[input]\nuse_gnss = 'maybe'\n", "expected true or false"),
        ("[bundle]\nanchor_frames = 9\n", "anchor_frames must be 0 to 5"),
        ("[bundle_adjuster]\nanchor_frames = 9\n", "anchor_frames must be 0 to 5"),  # the old place
        ("[bundle]\nrefine_intrinsics = 'all'\n", "refine_intrinsics must be"),
        ("[depth]\nframes = 'every'\n", "depth.frames must be one of"),
        ("[matcher\n", "cannot parse config"),
    ],
)
def test_bad_config_is_a_one_line_error(registry, tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises((ConfigError, PluginError), match=match) as exc:
        load_config(registry, p, stop_after="ba")
    assert "\n" not in str(exc.value)


def test_bad_override_syntax(registry) -> None:
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        parse_overrides(["width=512"])


def test_missing_config_file(registry, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(registry, tmp_path / "nope.toml")


def test_old_keys_move_to_their_core_sections_with_a_warning(registry, tmp_path: Path) -> None:
    """Keys of the core that used to sit in plugin tables still work for one release."""
    p = tmp_path / "old.toml"
    p.write_text("[bundle_adjuster]\nanchor_frames = 3\nmethod = 'trf'\n"
                 "[depth_model]\nwidth = 640\nframes = 'window'\n"
                 "[matcher]\nmax_width = 800\nmax_features = 1000\n"
                 "[fuser]\ndsm_cell = 0.5\n[clustering]\nmax_frames = 1\n")
    cfg = load_config(registry, p)
    assert cfg.bundle.anchor_frames == 3 and cfg.bundle_adjuster.params.method == "trf"
    assert cfg.depth.width == 640 and cfg.depth.frames == "window"
    assert cfg.matching.max_width == 800 and cfg.matcher.params.max_features == 1000
    assert cfg.products.dsm_cell == 0.5 and cfg.clustering.live
    assert len(cfg.deprecations) == 6
    assert any("bundle_adjuster.anchor_frames is now bundle.anchor_frames" in m for m in cfg.deprecations)
    saved = cfg.to_dict()
    assert "anchor_frames" not in saved["bundle_adjuster"] and "width" not in saved["depth_model"]
    assert "dsm_cell" not in saved["fuser"] and "max_width" not in saved["matcher"]
    # The new place wins over the old one.
    p.write_text("[depth]\nwidth = 512\n[depth_model]\nwidth = 640\n")
    cfg = load_config(registry, p)
    assert cfg.depth.width == 512 and "ignored" in cfg.deprecations[0]
