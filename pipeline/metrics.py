"""Image-quality metrics for images in [0, 1], and the mask scores of a decomposition's dynamic layer."""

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


def iou_and_f1(both: float, true: float, predicted: float) -> dict[str, float]:
    """IoU and F1 from pixel counts: ``both`` in both masks, ``true`` and ``predicted`` in each (of one image,
    or summed over a split for the pooled scores); both 1 when both masks are empty (nothing to find, nothing
    found)."""
    either, total = true + predicted - both, true + predicted
    return {"iou": both / either if either else 1.0, "f1": 2 * both / total if total else 1.0}


def mask_scores(predicted: Tensor, truth: Tensor) -> dict[str, float]:
    """IoU and F1 of boolean masks (any shape): ``|P & T| / |P | T|`` and ``2 |P & T| / (|P| + |T|)``, and the
    pixel counts they come from."""
    p, t = predicted.bool(), truth.bool()
    both, true, guessed = int((p & t).sum()), int(t.sum()), int(p.sum())
    return {**iou_and_f1(float(both), float(true), float(guessed)),
            "true_pixels": true, "predicted_pixels": guessed, "both_pixels": both}
