"""Ingestion: one image file to a :class:`~zedmap_gis.model.Frame` placed in the project frame.

Reads EXIF/XMP, applies the GNSS CSV, checks the frame against the flight's
camera and reference size (:mod:`zedmap_gis.frames.reference`: a resized copy
joins in the reference grid), resolves the intrinsics (the chain of
:mod:`zedmap_gis.frames.intrinsics`) and places the GNSS fix in the project
frame. A bad frame is reported and skipped, never the whole run lost.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from ..config import InputConfig
from ..errors import FrameError
from ..flight import FlightState
from ..frames import read_camera_file, read_frame, read_gnss_csv, resolve_camera
from ..frames.exif import is_image_file
from ..frames.intrinsics import camera_at_size
from ..frames.reference import FlightReference, choose_reference, mismatch
from ..georef.project import Placement
from ..model import CameraModel, Frame, GnssFix, LocalFrame
from ..progress import Progress


class Ingest:
    """Reads frames in stream order and keeps them (``frames``, by stream index) and the
    ones skipped (``skipped``: path and reason).

    ``config``: the ``[input]`` section; ``flight``: the flight state (its image
    size and camera are set by :meth:`prescan` or else the first frame); ``log``: the
    run log. ``reference``: the flight's camera and reference size, once known.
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
        self.reference: FlightReference | None = None
        self._reference_frame: Frame | None = None
        self._next_index = 0

    @property
    def local_frame(self) -> LocalFrame | None:
        """The project frame, once the first frame has been read."""
        return self.placement.local_frame

    def prescan(self, paths: Iterable[Any]) -> FlightReference | None:
        """Choose the flight's reference camera and size from every image header of a batch
        run (no pixels decoded): the most common size of the most common camera, not the
        first frame's. ``paths`` may hold stream pauses (ignored); an iterator (a live
        stream) is left alone (the first frame decides), as is a flight already started.
        Unreadable files are left for :meth:`read` to report. Returns the reference."""
        if not isinstance(paths, Sequence) or self.reference is not None or self.frames:
            return None
        frames = []
        for p in paths:
            if not isinstance(p, (str, Path)) or not is_image_file(Path(p)):
                continue
            try:
                frames.append(read_frame(p, decode=False))
            except (FrameError, OSError):
                continue
        ref = choose_reference(frames)
        if ref is None:
            return None
        self._set_reference(ref)
        self._reference_frame = next((f for f in frames if f.pixel_size == ref.size and mismatch(f, ref) is None),
                                     None)
        return ref

    def _set_reference(self, ref: FlightReference) -> None:
        self.reference = ref
        self.flight.size = ref.size
        self.log("flight_reference", **ref.to_dict(),
                 message=f"reference image size {ref.size[0]}x{ref.size[1]} ({ref.chosen})")

    def read(self, path: Path) -> Frame | None:
        """Read one frame and bring it into the project frame; ``None`` if skipped."""
        try:
            frame = read_frame(path)
            self._apply_gnss(frame)
            self._fit(frame, path)
            frame.camera = self._camera(frame)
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

    def _fit(self, frame: Frame, path: Path) -> None:
        """Check ``frame`` against the flight's camera and reference size (the first frame
        sets them in a stream); a resized copy is moved into the reference pixel grid."""
        ref = self.reference
        if ref is None:
            ref = FlightReference.of(frame)
            self._set_reference(ref)
        reason = mismatch(frame, ref)
        if reason is not None:
            raise FrameError(reason, path)
        size = (frame.width, frame.height)
        if size != ref.size:
            frame.file_size = size
            frame.width, frame.height = ref.size
            frame.warnings.append(
                f"image is {size[0]}x{size[1]}, a {size[0] / ref.size[0]:.1%} copy of the flight's "
                f"{ref.size[0]}x{ref.size[1]} images: used in their pixel grid with scaled intrinsics")

    def _camera(self, frame: Frame) -> CameraModel:
        """The flight camera in the reference pixel grid, resolved once (from the first
        reference-size frame the scan found, else this one); bundle adjustment refines it."""
        if self.flight.camera is None:
            source = self._reference_frame or frame
            notes: list[str] = []
            cam = resolve_camera(source, self.camera_file, notes)  # a wrong camera file stops the run
            self.flight.camera = camera_at_size(cam, frame.width, frame.height)
            self._report_camera(self.flight.camera, source, notes)
        return self.flight.camera

    def _report_camera(self, cam: CameraModel, source: Frame, notes: list[str]) -> None:
        """The ``intrinsics`` event, and the warning of guessed intrinsics (loud for a default)."""
        self.log("intrinsics", source=cam.source, guessed=cam.guessed, fx=cam.fx, fy=cam.fy, cx=cam.cx,
                 cy=cam.cy, width=cam.width, height=cam.height, frame=str(source.path), notes=notes,
                 message=f"intrinsics: {cam.source}, f = {cam.fx:.1f} px at {cam.width}x{cam.height}")
        if not cam.guessed:
            return
        why = f" ({'; '.join(notes)})" if notes else ""
        if cam.source.startswith("default-focal-ratio"):
            msg = (f"NO FOCAL LENGTH IN EXIF{why}: GUESSING f = {cam.fx:.0f} px ({cam.source}); bundle "
                   "adjustment refines it, but give a camera file (--camera) or run 'zedmap calibrate'")
        else:
            msg = (f"intrinsics guessed from EXIF ({cam.source}, f = {cam.fx:.1f} px){why}: give a camera "
                   "file (--camera) for calibrated values ('zedmap calibrate' makes one from a flight)")
        self.log.warning(msg, path=str(source.path))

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
