"""The flight's reference camera and image size, and which frames can join it.

A flight is mapped in one pixel grid: the reference size, the most common size of the
most common camera (a batch run scans every header first), or the first frame's (a
stream). A uniformly resized copy of it joins the flight in that grid (its features
and depth views are decoded at the same working width; its own pixels, for GCP lists
and ``poses.json``, follow :attr:`~zedmap_gis.model.Frame.file_scale`). A frame from
another camera, at another focal length or in another aspect ratio is not used, with
a one-line reason.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..model import Frame, WindowResult
from .sensors import sensor_key

#: A resized copy's sides may each be rounded: the scale of one side must give the
#: other within this many pixels.
RESIZE_TOLERANCE_PX = 1.0
#: EXIF focal lengths differing by more than this (relative) are another zoom setting.
ZOOM_TOLERANCE = 0.02


@dataclass
class FlightReference:
    """The flight's camera and working size (pixels).

    ``camera_key``: :func:`~zedmap_gis.frames.sensors.sensor_key` of its make and model
    (``""`` when EXIF names none); ``camera_name`` as EXIF spells it; ``focal_mm``
    its EXIF focal length (``None`` when unknown); ``chosen`` says how it was chosen;
    ``sizes`` counts the frames per ``"WxH"`` (of the reference camera) and ``cameras``
    the frames per camera name, when every header was scanned."""

    size: tuple[int, int]
    camera_key: str = ""
    camera_name: str = ""
    focal_mm: float | None = None
    chosen: str = "the first frame"
    sizes: dict[str, int] = field(default_factory=dict)
    cameras: dict[str, int] = field(default_factory=dict)

    @classmethod
    def of(cls, frame: Frame, chosen: str = "the first frame") -> FlightReference:
        """The reference given by one frame (at its file's own size)."""
        return cls(size=frame.pixel_size, camera_key=sensor_key(frame.make, frame.model),
                   camera_name=camera_name(frame), focal_mm=frame.focal_mm, chosen=chosen)

    def to_dict(self) -> dict[str, object]:
        return {"size": list(self.size), "camera": self.camera_name or None, "focal_mm": self.focal_mm,
                "chosen": self.chosen, "sizes": dict(self.sizes), "cameras": dict(self.cameras)}


def camera_name(frame: Frame) -> str:
    """Make and model as EXIF writes them, the make once ("Canon PowerShot ELPH 300 HS")."""
    make, model = frame.make or "", frame.model or ""
    if make and model.casefold().startswith(make.casefold()):
        return model
    return " ".join(x for x in (make, model) if x)


def resize_scale(size: tuple[int, int], reference: tuple[int, int]) -> tuple[float, float] | None:
    """(x, y) scale of ``size`` over ``reference`` (pixels) when it is a uniformly resized
    copy (the sides rounded to whole pixels), else ``None`` (another aspect ratio)."""
    (w, h), (rw, rh) = size, reference
    if (w, h) == (rw, rh):
        return 1.0, 1.0
    if min(w, h, rw, rh) <= 0:
        return None
    by_width, by_height = w / rw, h / rh
    if abs(rh * by_width - h) > RESIZE_TOLERANCE_PX and abs(rw * by_height - w) > RESIZE_TOLERANCE_PX:
        return None
    return by_width, by_height


def mismatch(frame: Frame, reference: FlightReference) -> str | None:
    """Why ``frame`` (at its file's own size) cannot join the flight, in one line; ``None``
    when it can (the reference size or a uniformly resized copy of it)."""
    key = sensor_key(frame.make, frame.model)
    if key and reference.camera_key and key != reference.camera_key:
        return (f"another camera ({camera_name(frame)}) than the flight's ({reference.camera_name}): "
                "not used (one camera per flight)")
    f, fr = frame.focal_mm, reference.focal_mm
    if f and fr and abs(f / fr - 1.0) > ZOOM_TOLERANCE:
        return f"focal length {f:g} mm but the flight's is {fr:g} mm (another zoom setting): not used"
    (w, h), (rw, rh) = frame.pixel_size, reference.size
    if resize_scale((w, h), (rw, rh)) is None:
        return (f"image is {w}x{h}, not a resized copy of the flight's {rw}x{rh} images (another aspect "
                "ratio: another camera mode or a crop): not used")
    return None


def choose_reference(frames: Sequence[Frame]) -> FlightReference | None:
    """The reference of a whole flight (frames at their files' own sizes, in stream
    order): its most common camera, then that camera's most common size, then its most
    common focal length; ties go to the first in stream order. ``None`` without frames."""
    if not frames:
        return None
    cams = Counter(sensor_key(f.make, f.model) for f in frames)
    order = {k: i for i, k in reversed(list(enumerate(sensor_key(f.make, f.model) for f in frames)))}
    key = max(cams, key=lambda k: (cams[k], -order[k]))
    mine = [f for f in frames if sensor_key(f.make, f.model) == key]
    sizes = Counter(f.pixel_size for f in mine)
    first_size = {s: i for i, s in reversed(list(enumerate(f.pixel_size for f in mine)))}
    size = max(sizes, key=lambda s: (sizes[s], -first_size[s]))
    focals = Counter(round(f.focal_mm, 3) for f in mine if f.focal_mm)
    focal = max(focals, key=lambda x: focals[x]) if focals else None
    first = next(f for f in mine if f.pixel_size == size)
    names = Counter(camera_name(f) or "unknown camera" for f in frames)
    return FlightReference(
        size=size, camera_key=key, camera_name=camera_name(first), focal_mm=focal,
        chosen=f"the most common size of {len(frames)} frames" if len(sizes) > 1 or len(cams) > 1
        else f"all {len(frames)} frames",
        sizes={f"{w}x{h}": n for (w, h), n in sizes.most_common()}, cameras=dict(names.most_common()))


def intrinsics_report(frames: Mapping[int, Frame], windows: Sequence[WindowResult] = ()) -> dict[str, Any]:
    """What ``report.json`` says of the camera: the intrinsics' ``source`` (the step of the
    chain that gave them), ``guessed``, the focal length in pixels of the reference grid
    at ingestion (``fx_initial``) and as the last successful window (or the final
    adjustment) refined it (``fx_refined``), and the frames per file size with the
    resized copies' names and scales."""
    used = [frames[i] for i in sorted(frames)]
    cam = next((f.camera for f in used if f.camera is not None), None)
    if cam is None:
        return {"status": "no frames"}
    refined = next((w.camera for w in reversed(list(windows)) if not w.fallback and w.camera is not None), None)
    sizes = Counter(f"{w}x{h}" for w, h in (f.pixel_size for f in used))
    return {
        "source": cam.source,
        "guessed": cam.guessed,
        "width": cam.width,
        "height": cam.height,
        "fx_initial": cam.fx,
        "fx_refined": refined.fx if refined is not None else None,
        "refined_change": refined.fx / cam.fx - 1.0 if refined is not None else None,
        "k1_refined": refined.k1 if refined is not None else None,
        "k2_refined": refined.k2 if refined is not None else None,
        "frames_by_file_size": dict(sizes.most_common()),
        "resized": {f.name: round(f.file_scale[0], 6) for f in used if f.file_size is not None},
    }
