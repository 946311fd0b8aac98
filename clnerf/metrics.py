"""Image quality metrics on host arrays in [0, 1]."""

from __future__ import annotations

import numpy as np


def psnr_from_mse(mse: float) -> float:
    """Peak signal-to-noise ratio for a peak of 1: ``-10 log10(mse)``."""
    return float(-10.0 * np.log10(max(float(mse), 1e-20)))


def psnr(pred: np.ndarray, target: np.ndarray) -> float:
    return psnr_from_mse(np.mean((np.asarray(pred, np.float64) - target) ** 2))


def _gaussian_blur(x: np.ndarray, sigma: float = 1.5, radius: int = 5) -> np.ndarray:
    """Separable Gaussian filter over the first two axes ('valid' region)."""
    t = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (t / sigma) ** 2)
    k /= k.sum()
    for axis in (0, 1):
        x = np.apply_along_axis(lambda v: np.convolve(v, k, mode="valid"), axis, x)
    return x


def ssim(pred: np.ndarray, target: np.ndarray) -> float:
    """Structural similarity (Wang et al. 2004: 11x11 Gaussian window with
    sigma 1.5, K1 = 0.01, K2 = 0.03), averaged over channels and pixels."""
    x, y = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mx, my = _gaussian_blur(x), _gaussian_blur(y)
    sxx = _gaussian_blur(x * x) - mx * mx
    syy = _gaussian_blur(y * y) - my * my
    sxy = _gaussian_blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s.mean())
