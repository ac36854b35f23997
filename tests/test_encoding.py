"""Positional encoding: size, the seed's ordering, hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from geometry import InputError, encoded_size, positional_encoding


@pytest.mark.parametrize("dim, L", [(1, 1), (2, 6), (3, 10), (4, 4)])
def test_size_is_2LD(dim, L):
    out = positional_encoding(torch.zeros(5, dim), L)
    assert out.shape == (5, 2 * L * dim) == (5, encoded_size(dim, L, False))
    assert positional_encoding(torch.zeros(5, dim), L, include_input=True).shape == (5, 2 * L * dim + dim)


def test_values_at_zero_are_sines_zero_cosines_one_in_seed_order():
    out = positional_encoding(torch.zeros(2), 2)
    # per frequency: sin(x), sin(y), cos(x), cos(y)
    assert out.tolist() == [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0]


def test_values_at_quarter_by_hand():
    p = torch.tensor([0.25, 0.0], dtype=torch.float64)
    out = positional_encoding(p, 3)
    # k=0: sin(pi/4), sin(0), cos(pi/4), cos(0); k=1: sin(pi/2), 0, cos(pi/2), 1; k=2: sin(pi), 0, cos(pi), 1
    r = math.sqrt(0.5)
    expected = torch.tensor([r, 0, r, 1, 1, 0, 0, 1, 0, 0, -1, 1], dtype=torch.float64)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


def test_include_input_puts_raw_coordinates_first():
    p = torch.tensor([0.3, -0.2, 0.9])
    out = positional_encoding(p, 2, include_input=True)
    torch.testing.assert_close(out[:3], p)


def test_zero_frequencies_without_input_is_empty_and_negative_is_refused():
    assert positional_encoding(torch.zeros(4, 3), 0).shape == (4, 0)
    with pytest.raises(InputError, match="L must be >= 0"):
        positional_encoding(torch.zeros(3), -1)
