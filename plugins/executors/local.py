"""``serial`` and ``thread`` executors: per-cluster tasks in this process.

OpenCV, NumPy, Open3D and torch release the GIL in their heavy kernels, so
threads overlap depth estimation of one cluster with bundle adjustment of the
next.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.stages import ExecutorParams, Implementation


class SerialExecutor:
    """Runs each task at once, in the caller's thread (deterministic, easiest to debug)."""

    in_process = True

    def __init__(self, params: ExecutorParams, context: Any = None) -> None:
        self.params = params

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:
            fut.set_exception(exc)
        return fut

    def shutdown(self) -> None:
        pass


class ThreadExecutor:
    """A thread pool of ``workers`` threads (0 = one per CPU core)."""

    in_process = True

    def __init__(self, params: ExecutorParams, context: Any = None) -> None:
        workers = params.workers if params.workers > 0 else (os.cpu_count() or 1)
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="zedmap")

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        return self.pool.submit(fn, *args)

    def shutdown(self) -> None:
        self.pool.shutdown(wait=True)


@hookimpl
def zedmap_gis_executors() -> list[Implementation]:
    return [
        Implementation(
            name="serial",
            stage="executor",
            factory=SerialExecutor,
            summary="Runs depth and fusion tasks inline, one cluster after another.",
        ),
        Implementation(
            name="thread",
            stage="executor",
            factory=ThreadExecutor,
            summary="Runs depth and fusion tasks in a thread pool, overlapping the next window's BA.",
        ),
    ]
