"""Image-quality metrics for images in [0, 1]."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def mse_to_psnr(mse: float) -> float:
    """PSNR in dB for a peak value of 1: ``-10 log10(mse)``."""
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)


def mse(prediction: Tensor, target: Tensor) -> float:
    return float(torch.mean((prediction.float() - target.float()) ** 2))


def psnr(prediction: Tensor, target: Tensor) -> float:
    return mse_to_psnr(mse(prediction, target))


def pooled_psnr(mses: list[float]) -> float:
    """One PSNR from the MSE pooled over all pixels of equally sized images (D-NeRF's metrics notebook and
    TiNeuVox's ``metric.py``), not the mean of per-image PSNRs: ``-10 log10(mean of the images' MSEs)``."""
    return mse_to_psnr(sum(mses) / len(mses))
