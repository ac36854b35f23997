"""Vanilla NeRF's field (Mildenhall et al. 2020, Fig. 7): density from position only, colour from position
features and view direction.

``gamma_L(x)`` (L = 10) feeds an ``depth x width`` ReLU MLP with the input re-injected at ``skip``; a linear
head gives density (ReLU as in the paper; ``softplus`` is an option that cannot die) and a
``width`` feature, which together with ``gamma_4(d)`` passes one ``width / 2`` layer to a sigmoid RGB.
Positions are scaled into [-1, 1] by the scene box before encoding (the encoding's documented range).
With ``time_frequencies`` set it is T-NeRF: gamma_t(t) is concatenated to gamma(x) (and re-injected at the skip).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geometry.boxes import normalize_to_box
from models.encodings import PositionalEncoding
from models.field import FieldOutput, RadianceField, encode_time, require_times
from models.mlp import MLP


@dataclass(frozen=True)
class NeRFFieldConfig:
    position_frequencies: int = 10
    direction_frequencies: int = 4
    width: int = 256
    depth: int = 8
    skip: int = 4
    density_activation: str = "relu"  # relu (the paper) | softplus
    time_frequencies: int | None = None  # set: T-NeRF, gamma_t(t) joins gamma(x) at the trunk's input


class NeRFField(RadianceField):
    def __init__(self, config: NeRFFieldConfig, aabb: Tensor):
        super().__init__()
        self.config = config
        self.register_buffer("aabb", aabb.clone().float())
        self.position_encoding = PositionalEncoding(3, config.position_frequencies, include_input=True)
        self.direction_encoding = PositionalEncoding(3, config.direction_frequencies, include_input=True)
        self.time_encoding = None
        in_dim = self.position_encoding.out_dim
        if config.time_frequencies is not None:
            self.time_encoding = PositionalEncoding(1, config.time_frequencies, include_input=True)
            in_dim += self.time_encoding.out_dim
        skips = (config.skip,) if 0 < config.skip < config.depth else ()
        self.trunk = MLP(in_dim, 1, config.width, config.depth, skips=skips)
        self.feature = nn.Linear(config.width, config.width)
        self.color = nn.Sequential(
            nn.Linear(config.width + self.direction_encoding.out_dim, config.width // 2), nn.ReLU(inplace=True),
            nn.Linear(config.width // 2, 3),
        )

    def _trunk(self, positions: Tensor, times: Tensor | None) -> tuple[Tensor, Tensor]:
        encoded = self.position_encoding(normalize_to_box(positions, self.aabb))
        if self.time_encoding is not None:
            encoded = torch.cat([encoded, encode_time(self.time_encoding, require_times(times, "tnerf"))
                                 .to(encoded.dtype)], dim=-1)
        raw_density, hidden = self.trunk(encoded, return_features=True)
        raw = raw_density[..., 0].float()
        density = torch.relu(raw) if self.config.density_activation == "relu" else nn.functional.softplus(raw - 1.0)
        return density, hidden

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> FieldOutput:
        density, hidden = self._trunk(positions, times)
        features = torch.cat([self.feature(hidden), self.direction_encoding(viewdirs).to(hidden.dtype)], dim=-1)
        rgb = torch.sigmoid(self.color(features).float())
        return FieldOutput(density=density, rgb=rgb)

    def density(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        return self._trunk(positions, times)[0]
