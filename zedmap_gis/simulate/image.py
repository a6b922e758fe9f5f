"""From a rendered frame to the camera's 8-bit image: exposure, motion blur, sensor noise."""

from __future__ import annotations

import math

import cv2
import numpy as np


def finish_frame(
    rgb: np.ndarray,
    rng: np.random.Generator,
    gain: float = 1.0,
    blur_px: float = 0.0,
    blur_dir: tuple[float, float] = (0.0, 1.0),
    noise_sigma: float = 0.0,
) -> np.ndarray:
    """Exposure gain, linear motion blur (``blur_px`` long along image direction
    ``blur_dir`` (du, dv)), sensor noise (8-bit sigma), then 8-bit RGB."""
    img = rgb if gain == 1.0 else rgb * np.float32(gain)
    if blur_px >= 1.0:
        n = int(math.ceil(blur_px)) | 1
        k = np.zeros((n, n), dtype=np.float32)
        du, dv = blur_dir
        norm = math.hypot(du, dv) or 1.0
        du, dv = du / norm, dv / norm
        c = (n - 1) / 2.0
        for s in np.linspace(-blur_px / 2.0, blur_px / 2.0, 4 * n):
            k[int(round(c + s * dv)), int(round(c + s * du))] += 1.0
        k /= k.sum()
        img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)
    if noise_sigma > 0:
        out = rng.standard_normal(img.shape, dtype=np.float32)
        out *= np.float32(noise_sigma)
        out += img
    else:
        out = np.array(img, dtype=np.float32, copy=True)
    out += np.float32(0.5)
    np.clip(out, 0.0, 255.0, out=out)
    return out.astype(np.uint8)
