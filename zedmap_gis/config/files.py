"""Reading config files (TOML, YAML, JSON) and ``--set section.key=value`` overrides."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import ConfigError

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]


def _parse_literal(text: str) -> Any:
    """A CLI override value: a TOML literal when it parses as one, else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["depth.width=512", "matcher.name=sift"]`` to nested dicts."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        out.setdefault(section, {})[name] = _parse_literal(value.strip())
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML (``.toml``) or YAML (``.yaml``/``.yml``) or JSON config file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("config file not found", path)
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise ConfigError("config file must be .toml, .yaml, .yml or .json", path)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot parse config ({exc})", path) from None
    except Exception as exc:  # yaml.YAMLError without importing yaml at module level
        if type(exc).__module__.startswith("yaml"):
            raise ConfigError(f"cannot parse config ({exc})", path) from None
        raise
    if not isinstance(data, dict):
        raise ConfigError("config file must hold a table/mapping at the top level", path)
    # Paths in a file are relative to the file.
    inp = data.get("input")
    if isinstance(inp, dict):
        for key in ("images", "gnss", "camera", "markers"):
            if isinstance(inp.get(key), str) and inp[key] and not Path(inp[key]).is_absolute():
                inp[key] = str((path.parent / inp[key]).resolve())
    ctl = data.get("control")
    if isinstance(ctl, dict) and isinstance(ctl.get("gcp"), str) and ctl["gcp"] and not Path(ctl["gcp"]).is_absolute():
        ctl["gcp"] = str((path.parent / ctl["gcp"]).resolve())
    return data


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Section-wise merge of two raw config dicts (``over`` wins)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    return out
