"""Volume rendering: analytic opacities, one-hot weights, bounded sums, finite gradients."""

from __future__ import annotations

import math

import pytest
import torch

from geometry import (
    LAST_DELTA,
    accumulate,
    composite_depth,
    composite_rgb,
    deltas_from_t,
    packed_accumulate,
    packed_before,
    packed_distortion,
    packed_from,
    packed_median_depth,
    packed_weights,
    segment_starts,
    weights_from_density,
)


def test_last_delta_is_effectively_infinite():
    t = torch.tensor([1.0, 2.0, 4.0])
    deltas = deltas_from_t(t)
    assert deltas.tolist() == [1.0, 2.0, LAST_DELTA] and LAST_DELTA == 1e9


def test_deltas_scale_with_direction_norm():
    t = torch.tensor([[0.0, 1.0, 3.0]])
    d = torch.tensor([[0.0, 3.0, 4.0]])  # |d| = 5
    assert deltas_from_t(t, d)[0, :2].tolist() == [5.0, 10.0]


def test_constant_density_over_segment_composites_to_beer_lambert_opacity():
    sigma_value, length, n = 0.7, 2.0, 64
    t = torch.linspace(0.0, length, n + 1, dtype=torch.float64)[:-1]  # n samples, spacing length / n
    sigma = torch.full((n,), sigma_value, dtype=torch.float64)
    deltas = deltas_from_t(t, last_delta=length / n)  # a finite segment: the last one ends at `length`
    weights, _, _ = weights_from_density(sigma, deltas)
    torch.testing.assert_close(weights.sum(), torch.tensor(1 - math.exp(-sigma_value * length), dtype=torch.float64))


def test_huge_density_gives_one_hot_weight_and_depth_of_that_sample(device):
    t = torch.linspace(1.0, 3.0, 16, device=device)
    sigma = torch.zeros(16, device=device)
    sigma[5] = 1e8
    weights, _, _ = weights_from_density(sigma, deltas_from_t(t))
    expected = torch.zeros(16, device=device)
    expected[5] = 1.0
    torch.testing.assert_close(weights, expected)
    torch.testing.assert_close(composite_depth(weights, t), t[5:6])


def test_weights_sum_to_at_most_one_even_with_huge_optical_depths(device):
    g = torch.Generator().manual_seed(0)
    t = torch.sort(torch.rand(100, 32, generator=g) * 5, dim=-1).values.to(device)
    sigma = (torch.rand(100, 32, generator=g) * torch.logspace(-3, 3, 100)[:, None]).to(device)
    weights, _, _ = weights_from_density(sigma, deltas_from_t(t))
    assert (weights >= 0).all() and (accumulate(weights) <= 1 + 1e-6).all()
    # the last delta is 1e9, so any ray with density at its last sample is fully opaque
    torch.testing.assert_close(accumulate(weights), torch.ones(100, 1))


def test_transmittance_is_exclusive_product_of_survival():
    sigma = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    deltas = torch.tensor([0.2, 0.3, 0.1], dtype=torch.float64)
    _, transmittance, alpha = weights_from_density(sigma, deltas)
    # T_1 = 1, T_2 = exp(-0.1), T_3 = exp(-0.1 - 0.3)
    torch.testing.assert_close(transmittance, torch.exp(-torch.tensor([0.0, 0.1, 0.4], dtype=torch.float64)))
    torch.testing.assert_close(alpha, 1 - torch.exp(-torch.tensor([0.1, 0.3, 0.2], dtype=torch.float64)))


@pytest.mark.parametrize("magnitude", [1e-6, 1e-3, 1.0, 1e3, 1e6])
@pytest.mark.parametrize("num_samples", [1, 64])
def test_gradients_stay_finite_across_density_magnitudes(magnitude, num_samples):
    t = torch.linspace(2.0, 6.0, num_samples)
    sigma = torch.full((num_samples,), magnitude, requires_grad=True)
    rgb = torch.rand(num_samples, 3, requires_grad=True)
    weights, _, _ = weights_from_density(sigma, deltas_from_t(t))
    loss = composite_rgb(weights, rgb, background=1.0).sum() + composite_depth(weights, t).sum()
    loss.backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()


def test_empty_ray_composites_to_background():
    t = torch.linspace(0.0, 1.0, 8)
    weights, _, _ = weights_from_density(torch.zeros(8), deltas_from_t(t))
    color = composite_rgb(weights, torch.rand(8, 3), background=torch.tensor([0.2, 0.4, 0.6]))
    torch.testing.assert_close(color, torch.tensor([0.2, 0.4, 0.6]))


def test_segment_starts_point_at_each_rays_first_sample():
    ray_ids = torch.tensor([0, 0, 0, 2, 2, 5])
    assert segment_starts(ray_ids).tolist() == [0, 0, 0, 3, 3, 5]


def test_packed_compositing_matches_the_dense_layout_ray_by_ray():
    """Rays of different lengths (one empty) packed into one list give the dense per-ray weights, colour and
    depth, and the same gradients, even when earlier rays are opaque (large running sums)."""
    generator = torch.Generator().manual_seed(0)
    lengths = [5, 0, 1, 7, 3]
    sigma = [torch.rand(n, generator=generator) * 10 ** torch.randint(-2, 4, (n,), generator=generator) for n in lengths]
    deltas = [torch.rand(n, generator=generator) * 0.1 for n in lengths]
    rgb = [torch.rand(n, 3, generator=generator) for n in lengths]
    ray_ids = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    flat_sigma = torch.cat(sigma).requires_grad_()
    weights, transmittance, _ = packed_weights(flat_sigma, torch.cat(deltas), ray_ids)
    color = packed_accumulate(weights, ray_ids, len(lengths), torch.cat(rgb))
    opacity = packed_accumulate(weights, ray_ids, len(lengths))
    color.sum().backward()
    offset = 0
    for i, n in enumerate(lengths):
        s = sigma[i].clone().requires_grad_()
        w, tr, _ = weights_from_density(s, deltas[i])
        dense_color = accumulate(w, rgb[i]) if n else torch.zeros(3)
        torch.testing.assert_close(weights[offset:offset + n], w, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(transmittance[offset:offset + n], tr, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(color[i].detach(), dense_color.detach(), atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(opacity[i, 0].detach(), w.sum().detach(), atol=1e-6, rtol=1e-5)
        if n:
            dense_color.sum().backward()
            torch.testing.assert_close(flat_sigma.grad[offset:offset + n], s.grad, atol=1e-6, rtol=1e-4)
        offset += n


def test_packed_sums_before_and_from_each_sample_stay_within_its_ray():
    """Against per-ray loops on rays of different lengths (one empty): the sum over the earlier samples, and
    over the sample itself and the later ones; each ray's first sample has nothing before it, its last only
    itself from it."""
    lengths = [3, 0, 1, 4]
    values = torch.tensor([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0])
    ray_ids = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    before = packed_before(values, ray_ids)
    from_here = packed_from(values, ray_ids, len(lengths))
    torch.testing.assert_close(before, torch.tensor([0.0, 1.0, 3.0, 0.0, 0.0, 16.0, 48.0, 112.0]))
    torch.testing.assert_close(from_here, torch.tensor([7.0, 6.0, 4.0, 8.0, 240.0, 224.0, 192.0, 128.0]))
    assert from_here.dtype == values.dtype
    torch.testing.assert_close(before + from_here, torch.tensor([7.0, 7.0, 7.0, 8.0, 240.0, 240.0, 240.0, 240.0]))


def test_packed_distortion_is_the_double_sum_ray_by_ray_and_its_analytic_values():
    """Against the O(n^2) definition on rays of different lengths (one empty), with gradients; and by hand: one
    sample is w^2 interval / 3, two samples a distance d apart add 2 w1 w2 d."""
    generator = torch.Generator().manual_seed(3)
    lengths, interval = [4, 0, 1, 6], 0.05
    weights = [torch.rand(n, generator=generator) / max(n, 1) for n in lengths]
    distances = [torch.sort(torch.rand(n, generator=generator) * 3).values for n in lengths]
    ray_ids = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    flat = torch.cat(weights).requires_grad_()
    losses = packed_distortion(flat, torch.cat(distances), interval, ray_ids, len(lengths))
    losses.sum().backward()
    offset = 0
    for i, n in enumerate(lengths):
        w = weights[i].clone().requires_grad_()
        s = distances[i]
        reference = (w[:, None] * w[None, :] * (s[:, None] - s[None, :]).abs()).sum() + (w * w).sum() * interval / 3
        torch.testing.assert_close(losses[i], reference.detach(), atol=1e-6, rtol=1e-5)
        if n:
            reference.backward()
            torch.testing.assert_close(flat.grad[offset:offset + n], w.grad, atol=1e-6, rtol=1e-5)
        offset += n
    one = packed_distortion(torch.tensor([0.6]), torch.tensor([2.0]), 0.3, torch.tensor([0]), 1)
    two = packed_distortion(torch.tensor([0.5, 0.4]), torch.tensor([1.0, 1.5]), 0.3, torch.tensor([0, 0]), 1)
    torch.testing.assert_close(one, torch.tensor([0.36 * 0.1]))
    torch.testing.assert_close(two, torch.tensor([2 * 0.5 * 0.4 * 0.5 + (0.25 + 0.16) * 0.1]))



def test_packed_median_depth_is_where_each_rays_opacity_reaches_one_half_as_a_fine_march_finds_it():
    """Random packed rays of constant density within each step: the crossing against a march of each ray in
    10,000 substeps; a ray whose opacity stays below 1/2 has none (0)."""
    generator = torch.Generator().manual_seed(3)
    counts = [5, 1, 12, 8, 3]
    ray_ids = torch.cat([torch.full((n,), r) for r, n in enumerate(counts)])
    dt = 0.1 + 0.2 * torch.rand(len(ray_ids), generator=generator, dtype=torch.float64)
    sigma = 4.0 * torch.rand(len(ray_ids), generator=generator, dtype=torch.float64)
    sigma[ray_ids == 4] = 0.1  # this ray stays nearly transparent
    t = torch.cat([torch.cumsum(d, 0) - d / 2 for d in dt.split(counts)]) + 2.0  # step middles from t = 2
    weights, transmittance, alpha = packed_weights(sigma, dt, ray_ids)
    depth = packed_median_depth(t, dt, transmittance, alpha, ray_ids, len(counts))
    for r, (steps, densities, middles) in enumerate(zip(dt.split(counts), sigma.split(counts), t.split(counts))):
        fine = torch.cat([torch.full((10_000,), float(s)) for s in densities])
        widths = torch.cat([torch.full((10_000,), float(d) / 10_000) for d in steps])
        ends = (middles[0] - steps[0] / 2) + torch.cumsum(widths.double(), 0)
        opacity = 1 - torch.exp(-torch.cumsum(fine.double() * widths, 0))
        if float(opacity[-1]) < 0.5:
            assert float(depth[r]) == 0.0
        else:
            assert float(depth[r]) == pytest.approx(float(ends[int((opacity >= 0.5).nonzero()[0])]), abs=1e-4)
    assert float(depth[4]) == 0.0 and float(depth[0]) > 2.0


def test_the_median_depth_ignores_a_faint_layer_that_pulls_the_expected_depth_forward():
    # a faint slab (opacity 1 - exp(-0.3 * 1) = 0.26) from t = 1 to 2, then an opaque one from t = 3
    t = torch.arange(0.05, 5.0, 0.1, dtype=torch.float64)
    sigma = torch.where((t > 1) & (t < 2), 0.3, 0.0) + torch.where(t > 3, 50.0, 0.0)
    ids = torch.zeros(len(t), dtype=torch.long)
    weights, transmittance, alpha = packed_weights(sigma, torch.full_like(t, 0.1), ids)
    median = float(packed_median_depth(t, torch.full_like(t, 0.1), transmittance, alpha, ids, 1))
    expected = float((weights * t).sum() / weights.sum())
    assert median == pytest.approx(3.0 + math.log(math.exp(-0.3) / 0.5) / 50.0, abs=1e-6)
    assert expected < median - 0.3  # the expected depth sits between the layers
