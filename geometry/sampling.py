"""Sample positions along rays: stratified (NeRF Eq. 2) and hierarchical by inverse CDF (NeRF Sec. 5.2).

Vocabulary: ``t`` are ray parameters of point samples ``[..., S]`` sorted ascending (a point is
``origin + t * direction``); ``bins`` are ``[..., M + 1]`` interval edges and ``weights [..., M]`` the
compositing weight of each interval. ``randomized=False`` gives the deterministic variant for evaluation.
"""

from __future__ import annotations

import torch
from torch import Tensor

from geometry.errors import InputError


def stratified_t(
    near: Tensor,  # [..., 1]
    far: Tensor,  # [..., 1]
    num_samples: int,
    randomized: bool,
    generator: torch.Generator | None = None,
) -> Tensor:
    """``[..., N]`` samples, one per bin: ``t_i ~ U(t_n + (i-1)/N (t_f - t_n), t_n + i/N (t_f - t_n))``.

    With ``randomized=False`` each sample is its bin's midpoint.
    """
    if num_samples < 1:
        raise InputError(f"num_samples must be at least 1, got {num_samples}")
    shape = (*near.shape[:-1], num_samples)
    if randomized:
        u = torch.rand(shape, generator=generator, dtype=near.dtype, device=near.device)
    else:
        u = torch.full(shape, 0.5, dtype=near.dtype, device=near.device)
    i = torch.arange(num_samples, dtype=near.dtype, device=near.device)
    return near + (i + u) / num_samples * (far - near)


def midpoints_to_bins(t: Tensor, near: Tensor, far: Tensor) -> Tensor:
    """Interval edges ``[..., S + 1]`` around samples ``t [..., S]``: midpoints between samples, near and far."""
    mids = 0.5 * (t[..., 1:] + t[..., :-1])
    return torch.cat([near, mids, far], dim=-1)


def sample_pdf(
    bins: Tensor,  # [..., M + 1]
    weights: Tensor,  # [..., M]
    num_samples: int,
    randomized: bool,
    generator: torch.Generator | None = None,
    eps: float = 1e-5,
) -> Tensor:
    """``[..., num_samples]`` sorted samples drawn from the piecewise-constant density ``weights`` on ``bins``.

    Inverse-CDF sampling: the CDF is piecewise linear; ``u`` is uniform (random) or evenly spaced (deterministic).
    The result is detached: sample positions are not differentiated through (NeRF stops this gradient too).
    """
    weights = weights.detach() + eps  # a ray with all-zero weights samples uniformly instead of dividing by 0
    pdf = weights / weights.sum(dim=-1, keepdim=True)
    cdf = torch.cumsum(pdf, dim=-1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], dim=-1).clamp(max=1.0)  # [..., M + 1]
    shape = (*cdf.shape[:-1], num_samples)
    if randomized:
        u = torch.rand(shape, generator=generator, dtype=cdf.dtype, device=cdf.device)
        u = u.sort(dim=-1).values
    else:
        u = torch.linspace(0.5 / num_samples, 1 - 0.5 / num_samples, num_samples, dtype=cdf.dtype, device=cdf.device)
        u = u.expand(shape).contiguous()
    upper = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, cdf.shape[-1] - 1)
    lower = upper - 1
    cdf_lo, cdf_hi = cdf.gather(-1, lower), cdf.gather(-1, upper)
    bin_lo, bin_hi = bins.detach().gather(-1, lower), bins.detach().gather(-1, upper)
    span = (cdf_hi - cdf_lo).clamp(min=eps)
    return bin_lo + (u - cdf_lo) / span * (bin_hi - bin_lo)


def merge_samples(t_a: Tensor, t_b: Tensor) -> Tensor:
    """Sorted union ``[..., A + B]`` of two sample sets (coarse + fine for the fine pass)."""
    return torch.cat([t_a, t_b], dim=-1).sort(dim=-1).values
