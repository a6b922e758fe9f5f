"""The machine-readable run log: one JSON object per line in ``OUT/run_log.jsonl``.

Every event has ``t`` (seconds since the run started), ``event`` and its own
fields, e.g. ``{"t": 1.2, "event": "frame_skipped", "path": "...", "reason": "..."}``.
Lines are flushed as they are written, so a crashed or interrupted run keeps
its log.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from .io import json_ready

logger = logging.getLogger("zedmap_gis")


class RunLog:
    """Appends JSON events to a file (thread-safe) and mirrors warnings to logging."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.t0 = time.monotonic()
        self._lock = threading.Lock()
        self._fh = open(path, "a", encoding="utf-8") if path is not None else None  # noqa: SIM115
        self.events: list[dict[str, Any]] = []

    def __call__(self, event: str, **fields: Any) -> None:
        # The record's own keys win; a field named like one of them keeps a prefix.
        fields = {(f"field_{k}" if k in ("t", "event") else k): v for k, v in fields.items()}
        record = {"t": round(time.monotonic() - self.t0, 4), "event": event, **fields}
        record = json_ready(record)
        with self._lock:
            self.events.append(record)
            if self._fh is not None:
                self._fh.write(json.dumps(record) + "\n")
                self._fh.flush()
        level = fields.get("level")
        if level == "warning":
            logger.warning(fields.get("message") or event)
        elif level == "error":
            logger.error(fields.get("message") or event)

    def warning(self, message: str, **fields: Any) -> None:
        self("warning", level="warning", message=message, **fields)

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
