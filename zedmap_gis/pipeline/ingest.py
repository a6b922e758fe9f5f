"""Ingestion: one image file to a :class:`~zedmap_gis.model.Frame` placed in the project frame.

Reads EXIF/XMP, applies the GNSS CSV, checks the image size against the
flight's, resolves the intrinsics (camera file, else EXIF) and places the
GNSS fix in the project frame. A bad frame is reported and skipped, never the
whole run lost.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import InputConfig
from ..errors import FrameError
from ..flight import FlightState
from ..frames import read_camera_file, read_frame, read_gnss_csv, resolve_camera
from ..georef.project import Placement
from ..model import CameraModel, Frame, GnssFix, LocalFrame
from ..progress import Progress


class Ingest:
    """Reads frames in stream order and keeps them (``frames``, by stream index) and the
    ones skipped (``skipped``: path and reason).

    ``config``: the ``[input]`` section; ``flight``: the flight state (its image
    size and camera are set by the first frame); ``log``: the run log.
    """

    def __init__(self, config: InputConfig, flight: FlightState, log: Any, progress: Progress) -> None:
        self.config = config
        self.flight = flight
        self.log = log
        self.progress = progress
        self.camera_file: CameraModel | None = read_camera_file(config.camera) if config.camera else None
        self.gnss_csv: dict[str, GnssFix] | None = read_gnss_csv(config.gnss) if config.gnss else None
        self.placement = Placement(config.crs, config.flight_height, log)
        self.frames: dict[int, Frame] = {}
        self.skipped: list[dict[str, str]] = []
        self._next_index = 0
        self._warned_guess = False

    @property
    def local_frame(self) -> LocalFrame | None:
        """The project frame, once the first frame has been read."""
        return self.placement.local_frame

    def read(self, path: Path) -> Frame | None:
        """Read one frame and bring it into the project frame; ``None`` if skipped."""
        try:
            frame = read_frame(path)
            self._apply_gnss(frame)
            self._check_size(frame, path)
            frame.camera = self._camera(frame, path)
            self.placement.place(frame)
        except FrameError as exc:
            self._skip(path, str(exc).removeprefix(f"{path}: "))
            return None
        frame.index = self._next_index
        self._next_index += 1
        self.frames[frame.index] = frame
        for w in frame.warnings:
            self.log("frame_warning", path=str(path), message=w)
        self.log("frame_ingested", **frame.summary())
        return frame

    def _apply_gnss(self, frame: Frame) -> None:
        if self.gnss_csv is not None:
            fix = self.gnss_csv.get(frame.name)
            if fix is not None:
                frame.gnss = fix
            elif frame.gnss is not None:
                frame.warnings.append("not in the GNSS CSV: using EXIF GPS")
        if not self.config.use_gnss:
            frame.gnss = None

    def _check_size(self, frame: Frame, path: Path) -> None:
        size = (frame.width, frame.height)
        if self.flight.size is None:
            self.flight.size = size
        elif size != self.flight.size:
            raise FrameError(
                f"image is {size[0]}x{size[1]} but the flight's images are "
                f"{self.flight.size[0]}x{self.flight.size[1]}",
                path,
            )

    def _camera(self, frame: Frame, path: Path) -> CameraModel:
        """The flight camera (resolved on the first frame; bundle adjustment refines it)."""
        if self.flight.camera is None:
            self.flight.camera = resolve_camera(frame, self.camera_file)
            if self.flight.camera.guessed and not self._warned_guess:
                self._warned_guess = True
                self.log.warning(
                    f"intrinsics guessed from EXIF ({self.flight.camera.source}, "
                    f"f = {self.flight.camera.fx:.1f} px): give a camera file (--camera) "
                    "for calibrated values ('zedmap calibrate' makes one from a flight)",
                    path=str(path),
                )
        return self.flight.camera

    def _skip(self, path: Path, reason: str) -> None:
        self.skipped.append({"path": str(path), "reason": reason})
        self.log("frame_skipped", level="warning", path=str(path), reason=reason,
                 message=f"skipped {path}: {reason}")
        self.progress.message(f"zedmap: skipped {path}: {reason}")

    def missing_from_gnss_csv(self) -> list[str]:
        """Images the GNSS CSV lists that the stream never had (neither used nor skipped)."""
        if self.gnss_csv is None:
            return []
        seen = {f.name for f in self.frames.values()} | {Path(s["path"]).name for s in self.skipped}
        return sorted(set(self.gnss_csv) - seen)
