"""A moving point's path from rays that saw it, one ray a time: the least-squares path through ``K`` knots
spaced evenly over the clip, piecewise linear between them, nearest to every ray (its distance to the ray
squared), with the knots' second differences as a smoothness term. A single camera a time cannot place a
moving point along its ray; neighbouring times from other cameras can, once the path ties them together."""

from __future__ import annotations

import torch
from torch import Tensor

from geometry.errors import InputError


def hat_weights(times: Tensor, knots: int) -> Tensor:
    """``times [N]`` in [0, 1] (held at the ends beyond) -> ``[N, K]``: the weights of a piecewise-linear path
    through ``knots`` positions at t = 0, 1/(K-1), ..., 1 (each row sums to 1, at most two non-zero)."""
    if knots < 2:
        raise InputError(f"a path needs at least 2 knots, got {knots}")
    scaled = times.clamp(0, 1) * (knots - 1)
    index = scaled.floor().long().clamp(max=knots - 2)
    fraction = scaled - index
    weights = torch.zeros(times.shape[0], knots, dtype=times.dtype, device=times.device)
    rows = torch.arange(times.shape[0], device=times.device)
    weights[rows, index] = 1 - fraction
    weights[rows, index + 1] = fraction
    return weights


def triangulate_path(origins: Tensor, directions: Tensor, times: Tensor, knots: int, smoothness: float = 1e-2,
                     weights: Tensor | None = None) -> Tensor:
    """The knots ``[K, 3]`` of the path p(t) = sum_k B_k(t) P_k (:func:`hat_weights`) that minimises
    ``sum_i w_i |(I - v_i v_i^T)(p(t_i) - o_i)|^2 / sum_i w_i + smoothness * sum_k |P_{k+1} - 2 P_k + P_{k-1}|^2``
    for rays ``origins [N, 3]``, ``directions [N, 3]`` (any length) at ``times [N]``, each of weight ``w [N]``
    (default 1): the point each ray saw, moving smoothly. Solved in closed form (normal equations, float64)."""
    if origins.shape[0] < 2:
        raise InputError(f"a path needs rays from at least 2 times, got {origins.shape[0]}")
    o, v = origins.double(), torch.nn.functional.normalize(directions.double(), dim=-1)
    w = torch.ones(o.shape[0], dtype=torch.float64) if weights is None else weights.double()
    w = w / w.sum()
    across = torch.eye(3, dtype=torch.float64) - v[:, :, None] * v[:, None, :]  # [N, 3, 3]: off the ray
    basis = hat_weights(times.double(), knots)  # [N, K]
    system = torch.einsum("n,nk,nl,nab->kalb", w, basis, basis, across).reshape(3 * knots, 3 * knots)
    rhs = torch.einsum("n,nk,nab,nb->ka", w, basis, across, o).reshape(3 * knots)
    if knots >= 3 and smoothness > 0:
        second = torch.zeros(knots - 2, knots, dtype=torch.float64)
        rows = torch.arange(knots - 2)
        second[rows, rows], second[rows, rows + 1], second[rows, rows + 2] = 1.0, -2.0, 1.0
        system = system + smoothness * torch.kron(second.T @ second, torch.eye(3, dtype=torch.float64))
    system = system + 1e-9 * torch.eye(3 * knots, dtype=torch.float64) * system.diagonal().mean()
    return torch.linalg.solve(system, rhs).reshape(knots, 3).to(origins.dtype)
