"""The resolved configuration of one run: core sections plus one chosen implementation per stage."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError
from .deprecated import move_deprecated
from .files import merge, read_config_file
from .schema import build_dataclass
from .sections import (
    CORE_SECTIONS,
    BundleConfig,
    ClusteringConfig,
    ControlConfig,
    DepthConfig,
    InputConfig,
    MatchingConfig,
    ProductsConfig,
)

if TYPE_CHECKING:
    from ..plugins import Registry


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

SECTIONS = (*CORE_SECTIONS, *DEFAULT_IMPLEMENTATIONS)

#: The stages a run ending at each stop point reaches.
STAGES_BY_STOP = {
    "clusters": ("frame_source",),
    "ba": ("frame_source", "matcher", "bundle_adjuster"),
    "depth": ("frame_source", "matcher", "bundle_adjuster", "depth_model", "executor"),
    "all": tuple(DEFAULT_IMPLEMENTATIONS),
}


@dataclass
class RunConfig:
    """The resolved configuration of one run (every default filled in).

    ``deprecations``: one message per old key that was moved to its new place
    (the runner logs them).
    """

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
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    deprecations: list[str] = field(default_factory=list)

    def stage(self, name: str) -> StageConfig:
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {name: dataclasses.asdict(getattr(self, name)) for name in CORE_SECTIONS}
        for stage in DEFAULT_IMPLEMENTATIONS:
            d[stage] = self.stage(stage).to_dict()
        d["output"] = self.output
        return d

    def save(self, path: Path) -> None:
        """Write the resolved config as JSON (atomically)."""
        from ..io.atomic import write_json_atomic  # not at import: io pulls in rasterio

        write_json_atomic(path, self.to_dict())


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def _stage_names(raw: dict[str, Any]) -> dict[str, str]:
    names = {}
    for stage, default in DEFAULT_IMPLEMENTATIONS.items():
        table = raw.get(stage, {})
        names[stage] = str(table.get("name", default)) if isinstance(table, dict) else default
    return names


def resolve_config(raw: dict[str, Any], registry: Registry, stop_after: str = "all") -> RunConfig:
    """Validate a raw config dict against the schema and the installed plugins.

    Stages that a run ending at ``stop_after`` does not reach are validated
    only if their implementation is installed (so that ``--stop-after
    clusters`` works without, say, the fusion backend). Old keys are moved to
    their new sections first (:mod:`zedmap_gis.config.deprecated`).
    """
    needed = STAGES_BY_STOP.get(stop_after, tuple(DEFAULT_IMPLEMENTATIONS))
    unknown = sorted(set(raw) - set(SECTIONS) - {"output"})
    if unknown:
        raise ConfigError(f"unknown config section {unknown[0]!r} (valid sections: {', '.join(SECTIONS)})")
    for key in SECTIONS:
        if key in raw and not isinstance(raw[key], dict):
            raise ConfigError(f"config section {key!r} must be a table")
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    names = _stage_names(raw)
    params_types: dict[str, type] = {}
    for stage, name in names.items():
        if name in registry.names(stage):
            params_types[stage] = registry.get(stage, name).impl.params_type
    deprecations = move_deprecated(raw, {s: _field_names(t) for s, t in params_types.items()})
    core: dict[str, Any] = {}
    for section, cls in CORE_SECTIONS.items():
        core[section] = build_dataclass(cls, raw.get(section, {}), section)
        core[section].check()
    if stop_after == "all":
        for w in core["products"].writers:
            registry.get("writer", w)
    stages: dict[str, StageConfig] = {}
    for stage, name in names.items():
        section = {k: v for k, v in raw.get(stage, {}).items() if k != "name"}
        if stage not in needed and stage not in params_types:
            from ..stages import BASE_PARAMS

            base = BASE_PARAMS[stage]
            params = build_dataclass(base, {k: v for k, v in section.items() if k in _field_names(base)}, stage)
            stages[stage] = StageConfig(name=name, params=params)
            continue
        reg = registry.get(stage, name)  # a one-line error naming the installed ones
        stages[stage] = StageConfig(name=name, params=build_dataclass(reg.impl.params_type, section, stage))
    output = raw.get("output", "")
    if isinstance(output, dict):
        output = output.get("dir", "")
    return RunConfig(output=str(output), deprecations=deprecations, **core, **stages)


def load_config(
    registry: Registry,
    path: str | Path | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    stop_after: str = "all",
) -> RunConfig:
    """Config file (optional) + overrides, validated."""
    raw: dict[str, Any] = read_config_file(path) if path else {}
    if overrides:
        raw = merge(raw, overrides)
    return resolve_config(raw, registry, stop_after)
