"""Atomic output: write to a temporary name beside the target, then rename.

A crash or an interrupted run never leaves a half-written product under the
final name, and an older complete file stays readable until it is replaced.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


@contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it over ``target`` on success.

    The temporary file keeps the target's suffix (drivers pick formats by
    suffix) and is removed if the block raises.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.stem}.{os.getpid()}.tmp{target.suffix}")
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(target: str | Path, data: bytes) -> Path:
    """Write a binary file atomically."""
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def write_text_atomic(target: str | Path, text: str) -> Path:
    """Write a text file atomically (UTF-8)."""
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(target)


def write_json_atomic(target: str | Path, data: Any) -> Path:
    """Write ``json_ready(data)`` atomically (indented, NaN written as null)."""
    text = json.dumps(json_ready(data), indent=2, allow_nan=False)
    return write_text_atomic(target, text + "\n")


def json_ready(obj: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """``obj`` with numpy arrays/scalars as lists/numbers, tuples as lists, keys as strings,
    paths as strings and NaN/inf as None, recursively.

    ``default`` (e.g. ``str``) converts any other value that JSON cannot hold;
    without it such values are left as they are.
    """
    if isinstance(obj, dict):
        return {str(k): json_ready(v, default) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v, default) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist(), default)
    if isinstance(obj, np.generic):
        return json_ready(obj.item(), default)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    if default is not None and not (obj is None or isinstance(obj, (bool, int, float, str))):
        return default(obj)
    return obj

