"""Plain ReLU MLPs. ``depth`` counts the hidden layers of width ``width`` (each Linear + ReLU), followed by one
linear output layer: "4x256" is four hidden layers of 256 units, as NeRF's "8x256" is eight."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from geometry.errors import InputError


class MLP(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, width: int = 256, depth: int = 4, skips: tuple[int, ...] = ()):
        """``skips``: hidden-layer indices whose input is concatenated with the network input (NeRF: (4,))."""
        super().__init__()
        if depth < 1 or width < 1:
            raise InputError(f"an MLP needs depth >= 1 and width >= 1, got depth={depth} width={width}")
        self.in_dim, self.out_dim, self.skips = in_dim, out_dim, tuple(skips)
        layers = []
        for i in range(depth):
            fan_in = in_dim if i == 0 else width + (in_dim if i in self.skips else 0)
            layers.append(nn.Linear(fan_in, width))
        self.hidden = nn.ModuleList(layers)
        self.output = nn.Linear(width, out_dim)

    def forward(self, x: Tensor, return_features: bool = False):
        h = x
        for i, layer in enumerate(self.hidden):
            if i in self.skips:
                h = torch.cat([h, x], dim=-1)
            h = torch.relu_(layer(h))
        out = self.output(h)
        return (out, h) if return_features else out


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
