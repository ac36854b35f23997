"""The evaluation metrics against hand computations and a slow reference: pooled PSNR (D-NeRF's protocol) and
SSIM without padding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.evaluate import ssim
from pipeline.metrics import pooled_psnr, psnr


def test_pooled_psnr_pools_the_error_where_the_mean_of_psnrs_does_not():
    target = torch.zeros(4, 4, 3)
    a, b = target + 0.1, target + 0.2  # MSE 0.01 (20 dB) and 0.04 (13.98 dB)
    assert psnr(a, target) == pytest.approx(20.0) and psnr(b, target) == pytest.approx(-10 * math.log10(0.04))
    # pooled: the MSE of all 32 pixels is (0.01 + 0.04) / 2 = 0.025 -> 16.02 dB, below the mean of the two, 16.99
    assert pooled_psnr([0.01, 0.04]) == pytest.approx(-10 * math.log10(0.025))
    assert pooled_psnr([0.01, 0.04]) < (psnr(a, target) + psnr(b, target)) / 2


def _reference_ssim_valid(x: np.ndarray, y: np.ndarray, size: int = 11, sigma: float = 1.5) -> float:
    """Slow SSIM: every window that fits inside the image (no padding), Gaussian weights, per channel
    (Wang et al. 2004, Eq. 13, C1 = 0.01^2, C2 = 0.03^2 for a peak of 1), averaged."""
    g = np.exp(-((np.arange(size) - size // 2) ** 2) / (2 * sigma**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01**2, 0.03**2
    values = []
    for c in range(x.shape[2]):
        for i in range(x.shape[0] - size + 1):
            for j in range(x.shape[1] - size + 1):
                px, py = x[i:i + size, j:j + size, c], y[i:i + size, j:j + size, c]
                mx, my = (w * px).sum(), (w * py).sum()
                vx, vy = (w * (px - mx) ** 2).sum(), (w * (py - my) ** 2).sum()
                cov = (w * (px - mx) * (py - my)).sum()
                values.append((2 * mx * my + c1) * (2 * cov + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2)))
    return float(np.mean(values))


def test_valid_ssim_matches_a_slow_windowed_reference_and_differs_from_same_padding():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(16, 18, 3, generator=g, dtype=torch.float64)
    prediction = (target + 0.1 * torch.randn(16, 18, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    reference = _reference_ssim_valid(prediction.numpy(), target.numpy())
    assert ssim(prediction, target, "valid") == pytest.approx(reference, abs=1e-5)
    assert abs(ssim(prediction, target, "same") - reference) > 1e-4  # the borders count there
    assert ssim(target, target, "valid") == pytest.approx(1.0)
