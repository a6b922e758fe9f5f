"""``marigold-dc``: Marigold with Marigold-DC test-time guidance by the anchors.

Algorithm (Viola et al., "Marigold-DC: Zero-Shot Monocular Depth Completion
with Guided Diffusion", ICCV 2025), per ensemble member:

1. Encode the reference image with the VAE; draw the initial depth latent
   from a generator seeded by the request.
2. Learned affine to metres: ``D = s^2 * (c_max - c_min) * d + t^2 * c_min``
   where ``d`` in [0, 1] is the decoded relative depth, ``c_min, c_max`` the
   anchor range (here robust percentiles, ``range_percentile``) and
   ``s = t = 1`` at the start (squares keep depth increasing with ``d``).
   For a disparity model the same is done in 1/z.
3. At every DDIM step: run the UNet on [image latent, depth latent], form
   the predicted clean latent (Tweedie), decode it, map it to metres, and
   take the L1 + L2 loss between the map bilinearly sampled at the anchor
   pixels and the anchor depths (optionally weighted by ``1 / sigma``;
   anchors far outside the current residual distribution are left out of
   the step, ``outlier_gate``).
   Back-propagate to the depth latent and to ``(s, t)``, rescale the latent
   gradient to the norm of the predicted noise, take one Adam step on both,
   then the regular DDIM step from the updated latent.
4. Decode the final latent and map it to metres with the final affine.

The members' per-pixel median is the depth; their spread feeds the
confidence. ``info`` holds ``anchor_residual_before_m`` (median
``|D - anchor|`` of the first step's prediction under the initial affine,
i.e. before any guidance), the final affine per member and the loss.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from zedmap_gis.metrics.statistics import NMAD_FACTOR
from zedmap_gis.model import DepthRequest

from .anchors import AnchorSet, rescale_uv, robust_range
from .backend import DiffusionDepthBackend, RawPrediction
from .components import DiffusionComponents
from .device import cpu_generator
from .fit import auto_threshold
from .latent import anchor_grid, processing_size, sample_at, to_reference, tweedie
from .output import robust_spread
from .params import MarigoldDCParams


class MarigoldDCDepth(DiffusionDepthBackend):
    """Marigold-DC guided diffusion depth (see the module docstring)."""

    name = "marigold-dc"
    flavour = "marigold"
    params: MarigoldDCParams

    def __init__(
        self,
        params: MarigoldDCParams,
        context: Any = None,
        components: DiffusionComponents | None = None,
    ) -> None:
        super().__init__(params, context, components)

    def extra_param_problems(self) -> list[str]:
        p = self.params
        out = []
        if p.lr_latent < 0 or p.lr_affine < 0:
            out.append("lr_latent and lr_affine must be >= 0")
        if not 0.0 <= p.range_percentile < 50.0:
            out.append(f"range_percentile must be in [0, 50) (got {p.range_percentile})")
        if p.outlier_gate < 0:
            out.append(f"outlier_gate must be >= 0 (got {p.outlier_gate})")
        return out

    def run(
        self,
        request: DepthRequest,
        anchors: AnchorSet,
        comps: DiffusionComponents,
        device: torch.device,
        seed: int,
    ) -> RawPrediction:
        p = self.params
        pipe = comps.marigold_pipeline()
        dtype = comps.dtype
        img = request.reference.image
        h, w = img.shape[:2]
        side = processing_size(p.processing_resolution, w, h, comps.vae_scale_factor)
        image, padding, _ = pipe.image_processor.preprocess(img, side, "bilinear", device, dtype)
        pph, ppw = image.shape[-2:]
        ph, pw = pph - padding[0], ppw - padding[1]
        grid = anchor_grid(rescale_uv(anchors.uv, (w, h), (pw, ph)), (ppw, pph), device)

        disparity = comps.prediction_type == "disparity"
        target_np = 1.0 / anchors.z if disparity else anchors.z
        target = torch.as_tensor(target_np, dtype=torch.float32, device=device)
        z_t = torch.as_tensor(anchors.z, dtype=torch.float32, device=device)
        lo, hi = robust_range(target_np, p.range_percentile)
        rng = hi - lo
        if p.sigma_weighting:
            wts = np.clip(np.median(anchors.sigma) / anchors.sigma, 0.1, 10.0)
        else:
            wts = np.ones(len(anchors))
        weights = torch.as_tensor(wts / wts.mean(), dtype=torch.float32, device=device)

        gate_floor = auto_threshold(anchors.z, anchors.sigma)  # never gate within this (metres)
        gen = cpu_generator(seed)
        with torch.no_grad():
            image_latent, noise = pipe.prepare_latents(image, None, gen, p.ensemble, 1)
        emb = comps.empty_text_embedding.to(device=device, dtype=dtype)
        scheduler = comps.scheduler

        def to_metric(rel: torch.Tensor, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return s**2 * rng * rel + t**2 * lo

        def to_depth(lin: torch.Tensor) -> torch.Tensor:
            return 1.0 / lin.clamp_min(1e-12) if disparity else lin

        members, before, affines, losses, gated_last = [], [], [], [], []
        for e in range(p.ensemble):
            scheduler.set_timesteps(p.steps, device=device)  # also resets LCM's step index
            latent = noise[e : e + 1].detach().float().clone().requires_grad_(True)
            s = torch.ones(1, device=device, requires_grad=True)
            t = torch.ones(1, device=device, requires_grad=True)
            opt = torch.optim.Adam([{"params": [s, t], "lr": p.lr_affine}, {"params": [latent], "lr": p.lr_latent}])
            img_lat = image_latent[e : e + 1]
            loss_value = float("nan")
            gated = 0
            for i, ts in enumerate(scheduler.timesteps):
                opt.zero_grad(set_to_none=True)
                unet_in = torch.cat([img_lat, latent.to(dtype)], dim=1)
                out = comps.unet(unet_in, ts, encoder_hidden_states=emb, return_dict=False)[0]
                out = out.float()
                x0, eps = tweedie(scheduler, out, latent, ts)
                rel = pipe.decode_prediction(x0.to(dtype)).float()
                pred = sample_at(to_metric(rel, s, t), grid)[0]
                diff = pred - target
                with torch.no_grad():
                    resid = (to_depth(pred) - z_t).abs()  # metres
                    if i == 0:
                        before.append(float(resid.median()))
                    w_step = weights
                    if p.outlier_gate > 0:
                        med = resid.median()
                        mad = NMAD_FACTOR * (resid - med).abs().median()
                        keep = resid <= torch.clamp_min(med + p.outlier_gate * mad, gate_floor)
                        w_step = weights * keep
                        gated = int((~keep).sum())
                norm = w_step.sum().clamp_min(1e-12)
                loss = ((w_step * diff.abs()).sum() + (w_step * diff**2).sum()) / norm
                loss.backward()
                loss_value = float(loss.detach())
                with torch.no_grad():
                    if latent.grad is not None:
                        gnorm = float(latent.grad.norm())
                        latent.grad.mul_(float(eps.norm()) / max(gnorm, 1e-8))
                opt.step()
                with torch.no_grad():
                    latent.data = scheduler.step(out.detach(), ts, latent.detach(), generator=gen).prev_sample
            with torch.no_grad():
                rel = pipe.decode_prediction(latent.detach().to(dtype)).float()
                members.append(to_depth(to_metric(rel, s, t)))
            a_eff = float(s.detach() ** 2 * rng)
            b_eff = float(t.detach() ** 2 * lo)
            affines.append({"scale": a_eff, "shift": b_eff})
            losses.append(loss_value)
            gated_last.append(gated)

        stack = to_reference(torch.cat(members, dim=0), padding, (h, w))  # (E, H, W) metres
        depth = np.median(stack, axis=0)
        info = {
            "processing_size": [int(pw), int(ph)],
            "prediction_type": comps.prediction_type,
            "anchor_residual_before_m": float(np.median(before)),
            "affine_space": "disparity" if disparity else "depth",
            "affine": affines,
            "final_loss": losses,
            "anchors_gated_last_step": gated_last,
            "lr_latent": p.lr_latent,
            "lr_affine": p.lr_affine,
        }
        return RawPrediction(depth=depth, spread=robust_spread(stack), info=info)
