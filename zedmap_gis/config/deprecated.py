"""Keys that moved to a core section, still accepted for one release with a warning.

Settings that the core reads used to sit in the plugin tables (the window
solver's knobs under ``[bundle_adjuster]``, the depth frames under
``[depth_model]``, the matching resolution under ``[matcher]``, the DSM cell
under ``[fuser]``); live windows were ``clustering.max_frames = 1``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .sections import BundleConfig, DepthConfig, MatchingConfig

#: Plugin table -> (core section, keys that moved there).
MOVED: dict[str, tuple[str, frozenset[str]]] = {
    "bundle_adjuster": ("bundle", frozenset(f.name for f in dataclasses.fields(BundleConfig))),
    "depth_model": ("depth", frozenset(f.name for f in dataclasses.fields(DepthConfig))),
    "matcher": ("matching", frozenset(f.name for f in dataclasses.fields(MatchingConfig))),
    "fuser": ("products", frozenset({"dsm_cell"})),
}


def move_deprecated(raw: dict[str, Any], plugin_keys: dict[str, set[str]]) -> list[str]:
    """Move old keys of ``raw`` (a raw config, changed in place) to their core sections.

    ``plugin_keys``: the parameter names of each stage's chosen implementation;
    a key the implementation itself declares stays with it. Returns one
    deprecation message per moved key (a key also given in its new place is
    dropped, the new one wins).
    """
    messages: list[str] = []
    for stage, (section, keys) in MOVED.items():
        table = raw.get(stage)
        if not isinstance(table, dict):
            continue
        for key in sorted(set(table) & keys - plugin_keys.get(stage, set())):
            value = table.pop(key)
            target = raw.setdefault(section, {})
            if not isinstance(target, dict):
                continue  # reported as a bad section by the caller
            if key in target:
                messages.append(f"{stage}.{key} is now {section}.{key}; the old key is ignored "
                                f"since {section}.{key} is given")
                continue
            target[key] = value
            messages.append(f"{stage}.{key} is now {section}.{key} (the old key is accepted until 0.3)")
    clu = raw.get("clustering")
    if isinstance(clu, dict) and clu.get("max_frames") == 1 and "live" not in clu:
        clu.pop("max_frames")
        clu["live"] = True
        messages.append("clustering.max_frames = 1 is now clustering.live = true "
                        "(the old form is accepted until 0.3)")
    return messages
