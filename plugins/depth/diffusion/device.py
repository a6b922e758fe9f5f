"""Which torch device and dtype a diffusion backend runs on."""

from __future__ import annotations

import torch

from zedmap_gis.errors import ZedmapError

_DTYPES = {
    "float32": torch.float32,
    "fp32": torch.float32,
    "float16": torch.float16,
    "fp16": torch.float16,
    "half": torch.float16,
    "bfloat16": torch.bfloat16,
    "bf16": torch.bfloat16,
}


def resolve_device(requested: str = "auto") -> torch.device:
    """``"auto"`` -> CUDA when ``torch.cuda.is_available()``, else the CPU.

    ``"cuda"`` (or ``"cuda:N"``) without a usable GPU is a one-line
    :class:`ZedmapError`; anything else but ``"cpu"`` too.
    """
    name = (requested or "auto").strip().lower()
    if name == "auto":
        return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ZedmapError(
                f"depth.device={requested!r} but torch sees no CUDA GPU "
                f"(torch {torch.__version__}); use device='auto' or 'cpu'"
            )
        return torch.device(name)
    raise ZedmapError(f"depth.device must be 'auto', 'cpu' or 'cuda', not {requested!r}")


def choose_device(request_device: str | None) -> torch.device:
    """The device of one prediction: the request's (``DepthRequest.device``, which the core
    fills from ``depth.device``); ``None``, ``""`` or ``"auto"`` detect it (CUDA when
    available). A request for CUDA without a GPU is a one-line :class:`ZedmapError`."""
    return resolve_device(request_device or "auto")


def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """``"auto"`` -> float16 on CUDA, float32 elsewhere; or an explicit dtype name."""
    key = (name or "auto").strip().lower()
    if key == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    if key not in _DTYPES:
        raise ZedmapError(f"depth_model.dtype must be auto, float32, float16 or bfloat16, not {name!r}")
    dtype = _DTYPES[key]
    if dtype == torch.float16 and device.type == "cpu":
        raise ZedmapError("depth_model.dtype=float16 is not supported on the CPU; use float32")
    return dtype


def cpu_generator(seed: int) -> torch.Generator:
    """A CPU generator seeded with ``seed``: the same noise on every device."""
    return torch.Generator(device="cpu").manual_seed(int(seed) % (2**63))
