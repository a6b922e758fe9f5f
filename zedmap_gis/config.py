"""One validated run configuration: file (TOML or YAML) + CLI overrides.

Layout (every key optional; stage tables take ``name`` plus that
implementation's parameters)::

    [input]
    images = "flight/images"     # folder of frames
    gnss = "flight/gnss.csv"     # optional, overrides EXIF
    camera = "flight/camera.json"
    markers = "flight/gcp_list.txt"
    crs = "auto"                 # or "EPSG:32633"
    flight_height = 60.0         # metres above ground, optional
    use_gnss = true

    [control]                    # optional ground control (surveyed markers)
    gcp = "flight/gcp_control.txt"
    check_points = ["GCP03"]     # markers of that list kept out of the fit
    sigma_xy = 0.03              # metres
    sigma_z = 0.05

    [clustering]
    min_overlap = 0.10
    mode = "auto"                # auto | overlap | triples

    [matcher]
    name = "orb"
    max_features = 4000

    [bundle_adjuster]
    name = "scipy"

    [depth_model]
    name = "stereo"
    width = 1024

    [fuser]
    name = "tsdf"

    [executor]
    name = "thread"
    workers = 2

    [products]
    writers = ["cog", "laz", "geojson", "poses", "report"]
    dsm_cell = 0.0               # metres, 0 = about twice the working GSD

Unknown keys and wrong types are errors naming the key and the choices.
The fully resolved config (every default filled in) is what each run saves
to ``OUT/used_config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError
from .plugins import Registry

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]


@dataclass
class InputConfig:
    """Where the frames and their side files are. Paths are relative to the
    current directory (CLI) or to the config file (paths inside a file)."""

    images: str = ""
    gnss: str | None = None
    camera: str | None = None
    markers: str | None = None
    crs: str = "auto"
    flight_height: float | None = None
    use_gnss: bool = True


@dataclass
class ClusteringConfig:
    """Overlap-aware clustering (paper 3.2).

    ``min_overlap`` the footprint overlap with the cluster's first frame below
    which a cluster closes; ``mode`` ``"auto"`` (overlap with GNSS, fixed
    triples without), ``"overlap"`` or ``"triples"``; ``max_frames`` a hard
    cap on cluster length. ``max_frames = 1`` gives *live windows* (``--live``):
    after a first cluster of two frames, every frame is a cluster of its own,
    bundle-adjusted with the previous windows' last frames fixed (its pose
    anchors, which also serve as its stereo partners) and mapped as soon as it
    arrives: latency about one frame's processing instead of a whole strip's,
    a depth map per frame (the paper's clustering fuses one per cluster).
    ``hold_for_tail``: a cluster closed on overlap
    waits until the next one has three frames, so that a strip's short tail
    (one or two frames before a turn or the end) joins it instead of making a
    window of its own (false: emitted at once, two frame intervals sooner in
    ``zedmap watch``; a short tail is then adjusted and mapped against the
    previous window's anchors; no holding with ``max_frames`` below 3).
    """

    min_overlap: float = 0.10
    mode: str = "auto"
    max_frames: int = 15
    hold_for_tail: bool = True


@dataclass
class ControlConfig:
    """Ground control points: markers with surveyed coordinates that fix the georeference.

    ``gcp`` a GCP list (OpenDroneMap's ``gcp_list.txt`` format, see
    :mod:`zedmap_gis.metrics.markers`) whose markers are triangulated with the
    bundle-adjusted poses and tie the model frame to their coordinates in the
    final similarity (scale, rotation, shift: :mod:`zedmap_gis.control`),
    next to the GNSS fixes and gimbal attitudes; ``check_points`` names of
    markers of that list kept out of the fit (evaluated instead, as
    independent checks); ``sigma_xy`` / ``sigma_z`` (metres, one sigma) the
    trust in a control point's surveyed and triangulated position; a control
    point more than ``reject_k`` sigmas off the fit of the others is rejected
    (reported) while at least three remain. With three or more, a constant
    offset of the GNSS fixes (heights in another datum) is estimated and
    reported instead of pulling the fit. A flight without GNSS is
    georeferenced by three or more control points alone (project CRS:
    ``input.crs``, else the GCP list's own when projected, else its UTM zone).
    Without a GCP list the georeference comes from GNSS and gimbal attitudes
    alone, as in the paper.
    """

    gcp: str | None = None
    check_points: list[str] = field(default_factory=list)
    sigma_xy: float = 0.03
    sigma_z: float = 0.05
    reject_k: float = 4.0


@dataclass
class ProductsConfig:
    """Which writers run, the DSM grid and live previews.

    ``dsm_cell`` metres (0 = about twice the working GSD); ``preview_every``
    rewrite live DSM/ortho previews every N clusters in ``watch`` (0 = never).
    """

    writers: list[str] = field(default_factory=lambda: ["cog", "laz", "geojson", "poses", "report"])
    dsm_cell: float = 0.0
    preview_every: int = 3


@dataclass
class StageConfig:
    """A chosen implementation and its validated parameters (a dataclass)."""

    name: str
    params: Any

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, **dataclasses.asdict(self.params)}


DEFAULT_IMPLEMENTATIONS = {
    "frame_source": "folder",
    "matcher": "sift",
    "bundle_adjuster": "scipy",
    "depth_model": "stereo",
    "fuser": "tsdf",
    "executor": "thread",
}

SECTIONS = ("input", "control", "clustering", "products", *DEFAULT_IMPLEMENTATIONS)


@dataclass
class RunConfig:
    """The resolved configuration of one run."""

    input: InputConfig
    clustering: ClusteringConfig
    products: ProductsConfig
    frame_source: StageConfig
    matcher: StageConfig
    bundle_adjuster: StageConfig
    depth_model: StageConfig
    fuser: StageConfig
    executor: StageConfig
    output: str = ""
    control: ControlConfig = field(default_factory=ControlConfig)

    def stage(self, name: str) -> StageConfig:
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "input": dataclasses.asdict(self.input),
            "control": dataclasses.asdict(self.control),
            "clustering": dataclasses.asdict(self.clustering),
            "products": dataclasses.asdict(self.products),
        }
        for stage in DEFAULT_IMPLEMENTATIONS:
            d[stage] = self.stage(stage).to_dict()
        d["output"] = self.output
        return d

    def save(self, path: Path) -> None:
        """Write the resolved config as JSON (atomically)."""
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)


# --------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------
def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` (int -> float allowed)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        return [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "1", "0"):
            return value.lower() in ("true", "yes", "1")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            return int(value)
        except ValueError:
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return str(value)
    raise ConfigError(f"{where}: unsupported parameter type {_type_name(tp)}")


def build_dataclass(cls: type, values: dict[str, Any], where: str) -> Any:
    """Instantiate dataclass ``cls`` from ``values``; unknown keys and bad types are errors."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        valid = ", ".join(sorted(fields)) or "(none)"
        raise ConfigError(f"unknown key {where}.{unknown[0]} (valid keys: {valid})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _parse_literal(text: str) -> Any:
    """A CLI override value: a TOML literal when it parses as one, else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["depth_model.width=512", "matcher.name=sift"]`` to nested dicts."""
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


STAGES_BY_STOP = {
    "clusters": ("frame_source",),
    "ba": ("frame_source", "matcher", "bundle_adjuster"),
    "depth": ("frame_source", "matcher", "bundle_adjuster", "depth_model", "executor"),
    "all": tuple(DEFAULT_IMPLEMENTATIONS),
}


def resolve_config(
    raw: dict[str, Any], registry: Registry, stop_after: str = "all"
) -> RunConfig:
    """Validate a raw config dict against the schema and the installed plugins.

    Stages that a run ending at ``stop_after`` does not reach are validated
    only if their implementation is installed (so that ``--stop-after
    clusters`` works without, say, the fusion backend).
    """
    needed = STAGES_BY_STOP.get(stop_after, tuple(DEFAULT_IMPLEMENTATIONS))
    unknown = sorted(set(raw) - set(SECTIONS) - {"output"})
    if unknown:
        raise ConfigError(
            f"unknown config section {unknown[0]!r} (valid sections: {', '.join(SECTIONS)})"
        )
    for key in SECTIONS:
        if key in raw and not isinstance(raw[key], dict):
            raise ConfigError(f"config section {key!r} must be a table")
    inp = build_dataclass(InputConfig, raw.get("input", {}), "input")
    clu = build_dataclass(ClusteringConfig, raw.get("clustering", {}), "clustering")
    if clu.mode not in ("auto", "overlap", "triples"):
        raise ConfigError(f"clustering.mode must be auto, overlap or triples, not {clu.mode!r}")
    if not 0.0 < clu.min_overlap < 1.0:
        raise ConfigError("clustering.min_overlap must be between 0 and 1")
    if clu.max_frames < 1:
        raise ConfigError(f"clustering.max_frames must be at least 1, not {clu.max_frames}")
    prod = build_dataclass(ProductsConfig, raw.get("products", {}), "products")
    ctl = build_dataclass(ControlConfig, raw.get("control", {}), "control")
    if min(ctl.sigma_xy, ctl.sigma_z) <= 0 or ctl.reject_k <= 0:
        raise ConfigError("control.sigma_xy, control.sigma_z and control.reject_k must be positive")
    if stop_after == "all":
        for w in prod.writers:
            registry.get("writer", w)
    stages: dict[str, StageConfig] = {}
    for stage, default in DEFAULT_IMPLEMENTATIONS.items():
        section = dict(raw.get(stage, {}))
        name = str(section.pop("name", default))
        if stage not in needed and name not in registry.names(stage):
            from .stages import BASE_PARAMS

            params = build_dataclass(BASE_PARAMS[stage], {k: v for k, v in section.items()
                                                          if k in _field_names(BASE_PARAMS[stage])}, stage)
            stages[stage] = StageConfig(name=name, params=params)
            continue
        reg = registry.get(stage, name)
        params = build_dataclass(reg.impl.params_type, section, stage)
        stages[stage] = StageConfig(name=name, params=params)
    output = raw.get("output", "")
    if isinstance(output, dict):
        output = output.get("dir", "")
    return RunConfig(input=inp, clustering=clu, products=prod, output=str(output), control=ctl, **stages)


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def load_config(
    registry: Registry,
    path: str | Path | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    stop_after: str = "all",
) -> RunConfig:
    """Config file (optional) + overrides, validated."""
    raw: dict[str, Any] = read_config_file(path) if path else {}
    if overrides:
        # A new implementation name resets that stage's parameters from the file
        # only if they do not belong to the new implementation: validation reports it.
        raw = merge(raw, overrides)
    return resolve_config(raw, registry, stop_after)
