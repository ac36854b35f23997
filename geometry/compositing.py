"""Volume rendering of point samples along rays (Mildenhall et al. 2020, Eq. 3).

Vocabulary, fixed for this module:
- ``t [..., S]``: sorted ray parameters of the samples; ``sigma [..., S]``: densities there (>= 0);
- ``deltas [..., S]``: ``delta_i = (t_{i+1} - t_i) * |d|`` (world distance), with ``delta_S = LAST_DELTA``;
- ``alpha_i = 1 - exp(-sigma_i delta_i)``: the chance the ray stops within sample ``i``'s segment;
- ``transmittance_i = exp(-sum_{j<i} sigma_j delta_j)``: the chance it reaches sample ``i``;
- ``weights_i = transmittance_i * alpha_i``; they sum to the opacity, at most 1.
Colour is ``C = sum_i w_i c_i`` (+ ``(1 - opacity) * background``), depth ``D = sum_i w_i t_i``.
"""

from __future__ import annotations

import torch
from torch import Tensor

# The seed's choice for the last sample: an effectively infinite segment, so the ray ends there.
LAST_DELTA = 1e9


def deltas_from_t(t: Tensor, directions: Tensor | None = None, last_delta: float = LAST_DELTA) -> Tensor:
    """Segment lengths ``[..., S]``; scaled by ``|directions [..., 3]|`` so they are world distances."""
    deltas = t[..., 1:] - t[..., :-1]
    if directions is not None:
        deltas = deltas * directions.norm(dim=-1, keepdim=True)
    return torch.cat([deltas, torch.full_like(t[..., :1], last_delta)], dim=-1)


def alpha_from_density(sigma: Tensor, deltas: Tensor) -> Tensor:
    """``1 - exp(-sigma delta)`` computed as ``-expm1(-x)`` so tiny densities keep their precision."""
    return -torch.expm1(-sigma * deltas)


def transmittance_from_density(sigma: Tensor, deltas: Tensor) -> Tensor:
    """``T_i = exp(-sum_{j<i} sigma_j delta_j)`` (exclusive cumulative sum; T_1 = 1)."""
    optical_depth = sigma * deltas
    # Shift, never subtract: cumsum(x) - x cancels catastrophically when x_i is huge (the last delta is 1e9).
    exclusive = torch.cat([torch.zeros_like(optical_depth[..., :1]), optical_depth[..., :-1]], dim=-1).cumsum(-1)
    return torch.exp(-exclusive)


def weights_from_density(sigma: Tensor, deltas: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(weights, transmittance, alpha)``, each ``[..., S]``."""
    alpha = alpha_from_density(sigma, deltas)
    transmittance = transmittance_from_density(sigma, deltas)
    return transmittance * alpha, transmittance, alpha


def accumulate(weights: Tensor, values: Tensor | None = None) -> Tensor:
    """``sum_i w_i v_i``: ``values [..., S, C]`` -> ``[..., C]``; without values, the opacity ``[..., 1]``."""
    if values is None:
        return weights.sum(dim=-1, keepdim=True)
    return (weights[..., None] * values).sum(dim=-2)


def composite_rgb(weights: Tensor, rgb: Tensor, background: Tensor | float | None = None) -> Tensor:
    """Colour ``[..., 3]`` from ``rgb [..., S, 3]``; over ``background`` (a colour or ``[..., 3]``) if given."""
    color = accumulate(weights, rgb)
    if background is None:
        return color
    return color + (1.0 - accumulate(weights)) * torch.as_tensor(background, dtype=color.dtype, device=color.device)


def composite_depth(weights: Tensor, t: Tensor) -> Tensor:
    """Expected depth ``D = sum_i w_i t_i`` as ``[..., 1]`` (not normalised by opacity)."""
    return accumulate(weights, t[..., None])


# Packed samples: a flat list of ``M`` samples sorted by ray, ``ray_ids [M]`` naming each one's ray (the
# layout of nerfacc and instant-ngp). Rays keep only the samples that matter, so no work is spent on padding.


def segment_starts(ray_ids: Tensor) -> Tensor:
    """Index ``[M]`` of the first sample of each sample's ray, for ``ray_ids [M]`` sorted ascending."""
    index = torch.arange(ray_ids.shape[0], device=ray_ids.device)
    first = torch.ones_like(ray_ids, dtype=torch.bool)
    first[1:] = ray_ids[1:] != ray_ids[:-1]
    return torch.where(first, index, torch.zeros_like(index)).cummax(dim=0).values


def packed_transmittance(optical_depth: Tensor, ray_ids: Tensor) -> Tensor:
    """``T_i = exp(-sum_{j<i, same ray} sigma_j delta_j)`` for packed ``optical_depth [M]`` (``T = 1`` at a
    ray's first sample). One running sum over all rays, in float64 so differences stay exact."""
    running = optical_depth.double().cumsum(dim=0) - optical_depth.double()  # exclusive, over all rays
    return torch.exp(-(running - running[segment_starts(ray_ids)])).to(optical_depth.dtype)


def packed_weights(sigma: Tensor, deltas: Tensor, ray_ids: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(weights, transmittance, alpha)`` of packed samples, each ``[M]``."""
    alpha = alpha_from_density(sigma, deltas)
    transmittance = packed_transmittance(sigma * deltas, ray_ids)
    return transmittance * alpha, transmittance, alpha


def packed_accumulate(weights: Tensor, ray_ids: Tensor, num_rays: int, values: Tensor | None = None) -> Tensor:
    """Per-ray ``sum_i w_i v_i`` -> ``[num_rays, C]`` (``values [M, C]``); without values the opacity ``[R, 1]``."""
    src = weights[:, None] if values is None else weights[:, None] * values
    return torch.zeros(num_rays, src.shape[1], dtype=src.dtype, device=src.device).index_add(0, ray_ids, src)


def packed_median_depth(t: Tensor, dt: Tensor, transmittance: Tensor, alpha: Tensor, ray_ids: Tensor, num_rays: int,
                        level: float = 0.5) -> Tensor:
    """``[num_rays, 1]``: where each ray's accumulated opacity first reaches ``level``, as a ray parameter (a
    z-depth for rays of camera-z 1); 0 for a ray that never reaches it. Packed samples at ``t [M]`` (the middle
    of steps ``dt [M]`` long, in the same parameter), ``transmittance [M]`` in front of each and its ``alpha
    [M]``. Within the step that crosses, the density is constant, so the crossing lies
    ``ln(T / (1 - level)) / -ln(1 - alpha)`` of the way through it.

    Unlike the expected depth ``sum_i w_i t_i / sum_i w_i``, a faint layer in front of a surface (fog, a soft
    rim of density) does not pull it towards the camera: it is the depth of the surface that hides what lies
    behind it, the one a mesh should carry."""
    remaining = 1.0 - level
    crossing = (transmittance >= remaining) & (transmittance * (1 - alpha) < remaining)
    through = torch.log(transmittance[crossing] / remaining) / -torch.log1p(-alpha[crossing].clamp(max=1 - 1e-7))
    depth = t[crossing] + (through.clamp(0, 1) - 0.5) * dt[crossing]
    return torch.zeros(num_rays, 1, dtype=t.dtype, device=t.device).index_add(0, ray_ids[crossing], depth[:, None])


def packed_before(values: Tensor, ray_ids: Tensor) -> Tensor:
    """``[M]``: for each packed sample, the sum of ``values [M]`` over the same ray's earlier samples (``j < i``;
    0 at a ray's first sample). ``ray_ids [M]`` sorted ascending."""
    running = values.cumsum(dim=0) - values
    return running - running[segment_starts(ray_ids)]


def packed_from(values: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    """``[M]``: for each packed sample, the sum of ``values [M]`` over it and the same ray's later samples
    (``j >= i``), in float64 as :func:`packed_transmittance`, returned in ``values``' dtype."""
    v = values.double()
    total = torch.zeros(num_rays, dtype=v.dtype, device=v.device).index_add(0, ray_ids, v)
    return (total[ray_ids] - packed_before(v, ray_ids)).to(values.dtype)


def packed_distortion(weights: Tensor, distances: Tensor, interval: float, ray_ids: Tensor, num_rays: int) -> Tensor:
    """Mip-NeRF 360's distortion loss of each ray ``[num_rays]`` for packed samples at world ``distances [M]``
    along their rays (ascending within a ray), each the middle of an ``interval``-long step:
    ``sum_{i,j} w_i w_j |s_i - s_j| + 1/3 sum_i w_i^2 interval``. Small when a ray's weight is one short
    stretch (a surface), large when it is spread along the ray (fog, a soft layer). The double sum in
    linear time: ``2 sum_i w_i (s_i W_i - S_i)`` with ``W_i, S_i`` the ray's sums of ``w_j`` and ``w_j s_j`` over
    ``j < i`` (running sums in float64, as :func:`packed_transmittance`)."""
    w, s = weights.double(), distances.double()
    pairs = 2.0 * w * (s * packed_before(w, ray_ids) - packed_before(w * s, ray_ids))
    per_sample = (pairs + w * w * (interval / 3.0)).to(weights.dtype)
    return torch.zeros(num_rays, dtype=weights.dtype, device=weights.device).index_add(0, ray_ids, per_sample)

