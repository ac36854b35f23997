"""The path of a moving point from one ray a time (geometry.triangulation): exact on a path of its own form,
near a smooth one, and the closed form against a generic optimiser of the same objective."""

from __future__ import annotations

import math

import pytest
import torch

from geometry import InputError, hat_weights, triangulate_path


def _rays_at(points: torch.Tensor, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """One ray through each point ``[N, 3]`` from a camera 4 units away in a random direction (one camera a time,
    as a monocular video sees it)."""
    g = torch.Generator().manual_seed(seed)
    towards = torch.nn.functional.normalize(torch.randn(points.shape[0], 3, generator=g, dtype=points.dtype), dim=-1)
    origins = points - 4 * towards
    return origins, (points - origins) * 0.7  # any length: only the direction counts


def test_hat_weights_interpolate_linearly_between_evenly_spaced_knots():
    weights = hat_weights(torch.tensor([0.0, 0.25, 0.5, 1.0, -0.5, 2.0]), 3)
    expected = torch.tensor([[1, 0, 0], [0.5, 0.5, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1]], dtype=torch.float32)
    torch.testing.assert_close(weights, expected)
    with pytest.raises(InputError, match="at least 2 knots"):
        hat_weights(torch.zeros(3), 1)


def test_a_piecewise_linear_path_is_recovered_exactly_from_one_ray_a_time():
    """Rays from scattered cameras, each through the path's point at its time: the knots come back to 1e-6 (no
    smoothness, which would bend a path of kinks)."""
    knots = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.5, 0.2], [1.5, -0.5, 0.4], [1.0, -1.0, 0.0]], dtype=torch.float64)
    times = torch.linspace(0, 1, 40, dtype=torch.float64)
    points = hat_weights(times, 4) @ knots
    origins, directions = _rays_at(points)
    torch.testing.assert_close(triangulate_path(origins, directions, times, 4, smoothness=0.0), knots,
                               atol=1e-6, rtol=0)


def test_a_smooth_curve_is_followed_to_a_small_fraction_of_its_size():
    """The synthetic video's sphere: half a circle of radius 1.5 while bouncing once, 48 frames, 8 knots: every
    frame's point within 0.1 of the true one (a chord's sag between knots is 1.5 (1 - cos(pi / 14)) = 0.04)."""
    times = torch.linspace(0, 1, 48, dtype=torch.float64)
    angle = math.pi * times
    points = torch.stack([1.5 * torch.cos(angle), 1.5 * torch.sin(angle), 0.35 + 0.5 * torch.sin(angle)], dim=-1)
    origins, directions = _rays_at(points, seed=1)
    knots = triangulate_path(origins, directions, times, 8, smoothness=1e-3)
    assert (hat_weights(times, 8) @ knots - points).norm(dim=-1).max() < 0.1


def test_the_closed_form_minimises_its_objective():
    """With noisy rays, weights and smoothness, Adam on the same objective from the solution moves it nowhere
    lower: the normal equations are the objective's minimum (a wrong sign or a missing weight would not be)."""
    g = torch.Generator().manual_seed(2)
    times = torch.rand(30, generator=g, dtype=torch.float64)
    origins = torch.randn(30, 3, generator=g, dtype=torch.float64) * 3
    directions = torch.randn(30, 3, generator=g, dtype=torch.float64)
    weights = torch.rand(30, generator=g, dtype=torch.float64) + 0.5
    solution = triangulate_path(origins, directions, times, 5, smoothness=0.3, weights=weights)

    def objective(knots: torch.Tensor) -> torch.Tensor:
        v = torch.nn.functional.normalize(directions, dim=-1)
        rel = hat_weights(times, 5) @ knots - origins
        across = rel - (rel * v).sum(-1, keepdim=True) * v
        second = knots[2:] - 2 * knots[1:-1] + knots[:-2]
        return (weights * across.pow(2).sum(-1)).sum() / weights.sum() + 0.3 * second.pow(2).sum()

    best = objective(solution)
    for scale in (1e-3, 1e-1):  # nearby and farther perturbations are all worse
        perturbed = solution + scale * torch.randn(solution.shape, generator=g, dtype=torch.float64)
        assert objective(perturbed) > best
    knots = solution.clone().requires_grad_(True)
    objective(knots).backward()
    assert knots.grad.abs().max() < 1e-8  # the gradient vanishes at the solution
