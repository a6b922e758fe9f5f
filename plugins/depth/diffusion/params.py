"""Parameters of the diffusion depth backends (plain dataclasses: no torch import).

Every field has a default and is validated by the config against its type.
Units: pixels for resolutions, metres for depths and thresholds, seconds for
times. The processing width, device and seed are the core's ``[depth]``
section; the request carries them (:class:`zedmap_gis.model.DepthRequest`).
"""

from __future__ import annotations

from dataclasses import dataclass

from zedmap_gis.stages import DepthParams

#: Hugging Face repository of the Marigold depth model that Marigold-DC is built on
#: (the official Marigold-DC code uses v1-0; ``prs-eth/marigold-depth-v1-1`` also works).
MARIGOLD_REPO = "prs-eth/marigold-depth-v1-0"


@dataclass
class DiffusionDepthParams(DepthParams):
    """What every diffusion backend takes.

    ``depth_weights``: a local directory in diffusers layout (``unet/``,
    ``vae/``, ``scheduler/``, ``model_index.json`` and either
    ``text_encoder/`` + ``tokenizer/`` or ``empty_text_embedding.safetensors``)
    or a Hugging Face repository id looked up in the local Hugging Face cache.
    ``allow_download``: fetch missing files from the Hub (off by default: a run
    never downloads unless allowed). ``hf_cache``: the Hugging Face hub cache
    directory ("" = the default, ``$HF_HUB_CACHE`` or
    ``~/.cache/huggingface/hub``). ``variant``: weights variant such as
    ``"fp16"`` ("" = the default files). ``dtype``: ``"auto"`` (float16 on
    CUDA, float32 on the CPU), ``"float32"``, ``"float16"`` or ``"bfloat16"``.

    ``steps``: denoising steps (paper: 10). ``ensemble``: independent samples
    whose per-pixel median is the result (paper: 5). ``processing_resolution``:
    longer image side, pixels, at which the diffusion runs (0 = the request's
    own resolution, i.e. the processing ``width``); the depth is always
    returned at the request's resolution. ``timestep_spacing``: DDIM timestep
    spacing (``"trailing"``, as in Marigold-DC and Marigold v1-1, or
    ``"leading"``/``"linspace"``; ignored for LCM models).

    ``batch_size``: ensemble members per network call in ``unguided`` and
    ``murre`` (more is faster on a GPU and needs more memory; with DDIM the
    result does not depend on it); ``marigold-dc`` optimises its members one
    at a time.

    ``cpu_threads``: torch intra-op threads when running on the CPU (0 = leave
    torch's setting). The setting is process-wide; on small shared machines 1
    can be much faster than the default, as OpenMP threads contend with the
    other stages' work.

    ``fit_threshold``: RANSAC inlier threshold on anchor depth residuals,
    metres (0 = automatic: the larger of 3 median anchor sigmas and 2 % of the
    median anchor depth). ``ransac_iterations``: RANSAC hypotheses.
    ``min_anchors``: with fewer usable anchors no metric depth can be made:
    the map is all NaN (confidence 0, ``info["status"] = "too_few_anchors"``).
    ``min_confidence``: pixels with a lower confidence are set to NaN (0 =
    keep all). See ``docs/tuning.md#depth_model-diffusion``.
    """

    depth_weights: str = MARIGOLD_REPO
    allow_download: bool = False
    hf_cache: str = ""
    variant: str = ""
    dtype: str = "auto"
    steps: int = 10
    ensemble: int = 5
    processing_resolution: int = 0
    timestep_spacing: str = "trailing"
    batch_size: int = 1
    cpu_threads: int = 0
    fit_threshold: float = 0.0
    ransac_iterations: int = 256
    min_anchors: int = 3
    min_confidence: float = 0.0


@dataclass
class MarigoldDCParams(DiffusionDepthParams):
    """Marigold-DC guidance.

    ``lr_latent``: Adam learning rate of the depth latent (the latent gradient
    is rescaled to the norm of the predicted noise first, as in Marigold-DC).
    ``lr_affine``: Adam learning rate of the affine parameters (``scale`` and
    ``shift``, parametrised as squares so that depth stays an increasing
    function of the prediction). ``sigma_weighting``: weight each anchor's loss
    by ``median(sigma) / sigma`` (clipped to [0.1, 10]) instead of equally.

    Bundle-adjustment anchors, unlike the LiDAR points Marigold-DC was made
    for, contain a few gross outliers; two safeguards (0 turns each off,
    giving Marigold-DC's original behaviour): ``range_percentile``: the
    initial affine maps [0, 1] to the anchors' ``p``-th to ``(100 - p)``-th
    percentile range instead of their minimum and maximum;
    ``outlier_gate``: at every step, anchors whose residual (metres) exceeds
    the median residual by more than this many robust standard deviations
    (1.4826 x MAD), and the automatic fit threshold, are left out of that
    step's loss.
    """

    lr_latent: float = 0.05
    lr_affine: float = 0.005
    sigma_weighting: bool = True
    range_percentile: float = 2.0
    outlier_gate: float = 3.0


@dataclass
class UnguidedParams(DiffusionDepthParams):
    """Plain Marigold followed by a robust affine fit.

    ``align_resolution``: longer side, pixels, of the copies on which
    diffusers' Marigold pipeline aligns the scale and shift of the ensemble
    members before taking their median (0 = the processing resolution). Its
    BFGS alignment evaluates a per-pixel median about a thousand times, which
    at 1024 px takes minutes on a CPU; 256 px gives the same two numbers per
    member to well below the model's error.
    """

    align_resolution: int = 256


@dataclass
class MurreParams(DiffusionDepthParams):
    """Murre (sparse-depth-conditioned diffusion).

    ``norm_percentile``: the normalisation range is the anchors'
    ``p``-th to ``(100 - p)``-th percentiles (anchors outside are clipped to
    it) instead of their minimum and maximum, so that a few outliers do not
    squeeze the conditioning map (0 = minimum and maximum, as in Murre).

    ``depth_weights`` must be a local directory: Murre's checkpoint is not on
    the Hugging Face Hub. It is a diffusers pipeline directory whose UNet has
    ``3 * latent_channels + 1`` input channels (13 for Stable-Diffusion VAEs),
    concatenated as [image latent, sparse-depth latent, distance map, noisy
    depth latent]. ``max_depth``: anchors deeper than this are clipped before
    normalisation, metres (0 = no clipping; Murre uses 10 indoors, 80 outdoors).
    ``interp_k``: anchors used to fill each empty pixel of the sparse depth map
    (1 = nearest anchor, more = inverse-distance weighted).
    ``distance_norm``: how the distance-to-nearest-anchor map (pixels at the
    diffusion resolution) is scaled before it enters the UNet: ``"max"``
    (divided by its maximum, giving [0, 1]), ``"diagonal"`` (divided by the
    image diagonal) or ``"none"`` (pixels). It must match what the checkpoint
    was trained with.
    """

    depth_weights: str = ""
    max_depth: float = 0.0
    norm_percentile: float = 1.0
    interp_k: int = 1
    distance_norm: str = "max"
