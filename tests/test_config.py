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
    assert d["matcher"]["downsample"] == 0.5
    assert d["bundle_adjuster"]["name"] == "scipy" and d["bundle_adjuster"]["anchor_frames"] == 4
    assert d["depth_model"]["width"] == 1024
    assert d["input"]["crs"] == "auto"


def test_toml_file_and_overrides(registry, tmp_path: Path) -> None:
    (tmp_path / "imgs").mkdir()
    p = tmp_path / "run.toml"
    p.write_text(
        '[input]\nimages = "imgs"\ncrs = "EPSG:32633"\n'
        "[clustering]\nmin_overlap = 0.2\n"
        '[matcher]\nname = "sift"\nmax_features = 2000\n'
        "[bundle_adjuster]\ngnss_sigma_xy = 1\n"
    )
    cfg = load_config(registry, p, parse_overrides(["matcher.max_features=1500", "clustering.mode=triples"]),
                      stop_after="ba")
    assert cfg.input.images == str((tmp_path / "imgs").resolve())  # relative to the file
    assert cfg.matcher.name == "sift" and cfg.matcher.params.max_features == 1500
    assert cfg.clustering.min_overlap == 0.2 and cfg.clustering.mode == "triples"
    assert isinstance(cfg.bundle_adjuster.params.gnss_sigma_xy, float)  # int coerced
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
        ("[bundle_adjuster]\nanchor_frames = 9\n", "anchor_frames must be 0 to 5"),
        ("[bundle_adjuster]\nrefine_intrinsics = 'all'\n", "refine_intrinsics must be"),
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
