"""Multi-resolution tri-plane features (in the spirit of K-Planes / TensoRF / EG3D), pure PyTorch.

A point ``p`` in [-1, 1]^3 is projected on the xy, xz and yz planes; each plane of each level is bilinearly
sampled (``grid_sample``, which is the fastest CPU kernel for this we measured) and the three plane features
are multiplied (Hadamard product, as K-Planes: a feature is large only where all three projections agree);
levels are concatenated. Output ``[N, levels * channels]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.encodings import Encoding

PLANE_AXES = ((0, 1), (0, 2), (1, 2))


class TriPlaneEncoding(Encoding):
    def __init__(self, resolutions: tuple[int, ...] = (128, 256, 512), channels: int = 12,
                 init_range: tuple[float, float] = (0.1, 0.5), axes: tuple[tuple[int, int], ...] = PLANE_AXES,
                 in_dim: int = 3):
        super().__init__()
        self.axes, self.resolutions, self.channels = axes, tuple(resolutions), channels
        self.planes = nn.ParameterList(
            nn.Parameter(torch.empty(len(axes), channels, r, r).uniform_(*init_range)) for r in resolutions)
        self.in_dim, self.out_dim = in_dim, len(resolutions) * channels

    def forward(self, x: Tensor) -> Tensor:
        """``x [N, in_dim]`` in [-1, 1] (outside is clamped to the border) -> ``[N, out_dim]``."""
        n = x.shape[0]
        coords = torch.stack([x[:, list(a)] for a in self.axes]).view(len(self.axes), n, 1, 2)
        features = []
        for planes in self.planes:
            sampled = F.grid_sample(planes, coords.to(planes.dtype), mode="bilinear", padding_mode="border",
                                    align_corners=True)  # [P, C, N, 1]
            features.append(sampled[..., 0].prod(dim=0).T)  # [N, C]
        return torch.cat(features, dim=-1)

    def total_variation(self) -> Tensor:
        """Mean squared difference between neighbouring plane cells (smoothness prior, K-Planes Eq. 5)."""
        tv = 0.0
        for planes in self.planes:
            tv = tv + (planes[..., 1:, :] - planes[..., :-1, :]).pow(2).mean() \
                + (planes[..., :, 1:] - planes[..., :, :-1]).pow(2).mean()
        return tv / len(self.planes)
