"""Registration of the diffusion depth backends (``marigold-dc``, ``murre``, ``unguided``).

Importing this module, or listing plugins, never imports torch or diffusers:
the factories are ``"module:attribute"`` strings resolved only when a backend
is created, and the parameter dataclasses live in a torch-free module.
"""

from __future__ import annotations

from zedmap_gis.hookspecs import hookimpl
from zedmap_gis.stages import Implementation

from .diffusion.params import MarigoldDCParams, MurreParams, UnguidedParams

_REQUIRES = ("torch", "diffusers")
_PACKAGE = "zedmap_plugins.depth.diffusion"


@hookimpl
def zedmap_gis_depth_models() -> list[Implementation]:
    return [
        Implementation(
            name="marigold-dc",
            stage="depth_model",
            factory=f"{_PACKAGE}.marigold_dc:MarigoldDCDepth",
            params=MarigoldDCParams,
            summary=(
                "Marigold with Marigold-DC test-time guidance: the latent and a metric "
                "affine are optimised towards the anchors at every denoising step."
            ),
            requires=_REQUIRES,
            extra="diffusion",
            devices=("cpu", "cuda"),
        ),
        Implementation(
            name="murre",
            stage="depth_model",
            factory=f"{_PACKAGE}.murre:MurreDepth",
            params=MurreParams,
            summary=(
                "Murre: diffusion conditioned on the hole-filled anchor depth and a distance "
                "map, then a RANSAC linear fit to the anchors (local weights only)."
            ),
            requires=_REQUIRES,
            extra="diffusion",
            devices=("cpu", "cuda"),
        ),
        Implementation(
            name="unguided",
            stage="depth_model",
            factory=f"{_PACKAGE}.unguided:UnguidedDepth",
            params=UnguidedParams,
            summary=(
                "Plain Marigold relative depth, then a robust (RANSAC) affine fit to the "
                "anchors: the baseline without guidance."
            ),
            requires=_REQUIRES,
            extra="diffusion",
            devices=("cpu", "cuda"),
        ),
    ]
