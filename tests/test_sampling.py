"""Stratified samples stay in their bins; importance samples follow the weights."""

from __future__ import annotations

import torch

from geometry import merge_samples, midpoints_to_bins, sample_pdf, stratified_t


def test_stratified_samples_lie_inside_their_bins_and_are_sorted():
    near, far, n = torch.full((500, 1), 2.0), torch.full((500, 1), 6.0), 32
    t = stratified_t(near, far, n, randomized=True, generator=torch.Generator().manual_seed(0))
    edges = torch.linspace(2.0, 6.0, n + 1)
    assert (t >= edges[:-1] - 1e-6).all() and (t <= edges[1:] + 1e-6).all()
    assert (t[:, 1:] >= t[:, :-1]).all()
    # randomised samples fill their bins, not just the centres
    offsets = (t - edges[:-1]) / (4.0 / n)
    assert offsets.min() < 0.02 and offsets.max() > 0.98


def test_deterministic_samples_are_bin_midpoints():
    t = stratified_t(torch.tensor([[0.0]]), torch.tensor([[4.0]]), 4, randomized=False)
    assert t.tolist() == [[0.5, 1.5, 2.5, 3.5]]


def test_importance_samples_concentrate_where_the_weights_are():
    bins = torch.linspace(0.0, 10.0, 11).expand(200, 11)
    weights = torch.zeros(200, 10)
    weights[:, 7] = 1.0  # all mass in [7, 8]
    t = sample_pdf(bins, weights, 64, randomized=True, generator=torch.Generator().manual_seed(0))
    inside = ((t >= 7.0) & (t <= 8.0)).float().mean()
    assert inside > 0.99
    assert (t[:, 1:] >= t[:, :-1]).all()


def test_importance_samples_follow_a_two_bin_ratio():
    bins = torch.tensor([[0.0, 1.0, 2.0]])
    weights = torch.tensor([[1.0, 3.0]])  # a quarter of the mass in [0, 1]
    t = sample_pdf(bins, weights, 4000, randomized=False)
    assert abs(float((t < 1.0).float().mean()) - 0.25) < 0.01


def test_zero_weights_sample_uniformly():
    bins = torch.linspace(0.0, 1.0, 9)[None]
    t = sample_pdf(bins, torch.zeros(1, 8), 1000, randomized=False)
    assert abs(float(t.mean()) - 0.5) < 1e-3


def test_merge_and_bins_are_sorted_and_cover_near_far():
    t = torch.tensor([[1.0, 2.0, 3.0]])
    bins = midpoints_to_bins(t, torch.tensor([[0.5]]), torch.tensor([[3.5]]))
    assert bins.tolist() == [[0.5, 1.5, 2.5, 3.5]]
    merged = merge_samples(t, torch.tensor([[2.5, 0.75]]))
    assert merged.tolist() == [[0.75, 1.0, 2.0, 2.5, 3.0]]
