"""Input encodings behind one interface: ``in_dim``, ``out_dim``, ``forward(x [..., in_dim]) -> [..., out_dim]``.

- ``IdentityEncoding``: the raw coordinates (the "no encoding" baseline).
- ``PositionalEncoding``: NeRF's axis-aligned sin/cos ladder, the one implementation in ``geometry.encoding``.
- ``GaussianFourierEncoding``: Tancik et al. 2020's random Fourier features ``[sin(2 pi B x), cos(2 pi B x)]``,
  ``B ~ N(0, scale^2)``, fixed at construction from a seed.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from geometry.encoding import encoded_size, positional_encoding
from geometry.errors import InputError


class Encoding(nn.Module):
    in_dim: int
    out_dim: int


class IdentityEncoding(Encoding):
    def __init__(self, in_dim: int):
        super().__init__()
        self.in_dim = self.out_dim = in_dim

    def forward(self, x: Tensor) -> Tensor:
        return x


class PositionalEncoding(Encoding):
    def __init__(self, in_dim: int, num_frequencies: int, include_input: bool = False):
        super().__init__()
        if num_frequencies < 0:
            raise InputError(f"number of frequencies L must be >= 0, got {num_frequencies}")
        self.in_dim, self.num_frequencies, self.include_input = in_dim, num_frequencies, include_input
        self.out_dim = encoded_size(in_dim, num_frequencies, include_input)
        if self.out_dim == 0:
            raise InputError("positional encoding with L = 0 and no raw input has no features; use L >= 1")

    def forward(self, x: Tensor) -> Tensor:
        return positional_encoding(x, self.num_frequencies, self.include_input)


class GaussianFourierEncoding(Encoding):
    def __init__(self, in_dim: int, num_features: int = 256, scale: float = 5.0, seed: int = 0):
        super().__init__()
        if num_features < 1 or not scale > 0:
            raise InputError(f"Gaussian features need num_features >= 1 and scale > 0, got {num_features}, {scale}")
        generator = torch.Generator().manual_seed(seed)
        self.register_buffer("B", torch.randn(num_features, in_dim, generator=generator) * scale)
        self.in_dim, self.out_dim = in_dim, 2 * num_features

    def forward(self, x: Tensor) -> Tensor:
        angles = 2 * torch.pi * x @ self.B.T.to(x.dtype)
        return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def make_encoding(kind: str, in_dim: int, num_frequencies: int = 10, gauss_features: int = 256,
                  gauss_scale: float = 5.0, seed: int = 0) -> Encoding:
    """Encoding by name: ``none``, ``pe`` or ``gauss``."""
    if kind == "none":
        return IdentityEncoding(in_dim)
    if kind == "pe":
        return PositionalEncoding(in_dim, num_frequencies)
    if kind == "gauss":
        return GaussianFourierEncoding(in_dim, gauss_features, gauss_scale, seed)
    raise InputError(f"unknown encoding {kind!r}; choose none, pe or gauss")
