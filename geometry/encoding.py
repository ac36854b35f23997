"""Positional encoding (Mildenhall et al. 2020, Eq. 4) for inputs of any dimension.

``gamma(p) = (sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^{L-1} pi p), cos(2^{L-1} pi p))``, where for a
``D``-dimensional ``p`` each term is the vector over all coordinates: per frequency, the sines of all ``D``
coordinates, then the cosines of all ``D`` coordinates. The output has ``2 L D`` values (``D`` more, first,
when the raw input is kept).

Input range: coordinates are expected in ``[-1, 1]``. The lowest frequency, ``sin(pi p)``, then spans one
period over the range, so no two points inside it share an encoding; inputs outside it alias.
"""

from __future__ import annotations

import torch
from torch import Tensor

from geometry.errors import InputError


def encoded_size(in_dim: int, num_frequencies: int, include_input: bool) -> int:
    return 2 * num_frequencies * in_dim + (in_dim if include_input else 0)


def positional_encoding(p: Tensor, num_frequencies: int, include_input: bool = False) -> Tensor:
    """``p [..., D]`` -> ``[..., 2 L D (+ D)]`` in the order documented above."""
    if num_frequencies < 0:
        raise InputError(f"number of frequencies L must be >= 0, got {num_frequencies}")
    parts = [p] if include_input else []
    if num_frequencies > 0:
        scales = torch.pi * 2.0 ** torch.arange(num_frequencies, dtype=p.dtype, device=p.device)  # [L]
        angles = p[..., None, :] * scales[:, None]  # [..., L, D]
        # [..., L, 2, D] -> flatten: for each frequency, D sines then D cosines.
        parts.append(torch.stack([torch.sin(angles), torch.cos(angles)], dim=-2).flatten(-3))
    if not parts:
        return p[..., :0]
    return torch.cat(parts, dim=-1)
