"""The stage implementations of one run, created by name from the plugin registry.

Only the stages a run reaches are created (a missing optional dependency then
fails at once, before any work); the core never imports a backend itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import RunConfig
from ..plugins import Registry
from ..stages import StageContext


@dataclass
class Implementations:
    """``matcher`` and ``bundle_adjuster`` always; ``depth_model`` and ``executor`` for runs
    that make depth maps; ``writers`` (name, writer) for runs that write products.
    :meth:`new_fuser` makes a fuser (one per fusion volume)."""

    config: RunConfig
    registry: Registry
    context: StageContext
    matcher: Any = None
    bundle_adjuster: Any = None
    depth_model: Any = None
    executor: Any = None
    writers: list[tuple[str, Any]] = field(default_factory=list)

    @classmethod
    def create(cls, config: RunConfig, registry: Registry, context: StageContext, stop_after: str) -> Implementations:
        impl = cls(config, registry, context)
        impl.matcher = impl._create("matcher")
        impl.bundle_adjuster = impl._create("bundle_adjuster")
        if stop_after in ("depth", "all"):
            impl.depth_model = impl._create("depth_model")
            impl.executor = impl._create("executor")
        if stop_after == "all":
            impl.writers = [(name, registry.create("writer", name, registry.get("writer", name).impl.params_type(),
                                                   context)) for name in config.products.writers]
        return impl

    def _create(self, stage: str) -> Any:
        sc = self.config.stage(stage)
        return self.registry.create(stage, sc.name, sc.params, self.context)

    def new_fuser(self) -> Any:
        return self._create("fuser")

    def depth_devices(self) -> tuple[str, ...]:
        """The compute devices the depth model can use (``("cpu",)`` without one)."""
        if self.depth_model is None:
            return ("cpu",)
        return self.registry.get("depth_model", self.config.depth_model.name).impl.devices
