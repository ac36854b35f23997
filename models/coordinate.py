"""A coordinate network: encoding -> MLP -> sigmoid, mapping coordinates to colours in [0, 1]."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from models.encodings import Encoding
from models.mlp import MLP


class CoordinateMLP(nn.Module):
    def __init__(self, encoding: Encoding, out_dim: int = 3, width: int = 256, depth: int = 4):
        super().__init__()
        self.encoding = encoding
        self.mlp = MLP(encoding.out_dim, out_dim, width=width, depth=depth)

    def forward(self, coords: Tensor) -> Tensor:  # [..., in_dim] -> [..., out_dim]
        return self.from_features(self.encoding(coords))

    def from_features(self, features: Tensor) -> Tensor:
        """Colours from already-encoded inputs ``[..., encoding.out_dim]`` (fixed inputs are encoded once)."""
        return torch.sigmoid(self.mlp(features).float())
