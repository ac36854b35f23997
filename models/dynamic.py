"""Dynamic radiance fields. Time rides on the ray record (``times [..., 1]`` in [0, 1]), so they plug in behind
the same :class:`RadianceField` interface and renderers as the static ones.

- ``tnerf`` is :class:`models.nerf.NeRFField` with ``time_frequencies`` set: gamma(x) ++ gamma_t(t) into one
  MLP (the straightforward 6-D extension; the view direction enters the colour head as before).
- ``dnerf`` (Pumarola et al. 2021) is :class:`DeformedField`: a :class:`DeformationField`
  Psi_t(gamma(x), gamma(t)) -> dx, exactly zero at t = 0, wrapped around a canonical static field
  Psi_x(gamma(x + dx), gamma(d)) -> (c, sigma). The canonical field is any static field: composition, no copy.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geometry.errors import InputError
from models.encodings import PositionalEncoding
from models.field import FieldOutput, RadianceField, encode_time, normalize_to_box, require_times
from models.mlp import MLP
from models.rendering import HierarchicalRenderer


@dataclass(frozen=True)
class DeformationConfig:
    position_frequencies: int = 10
    time_frequencies: int = 10
    width: int = 256
    depth: int = 8
    skip: int = 4


class DeformationField(nn.Module):
    """Psi_t: offset ``dx [..., 3]`` (world units) that carries a point at time t to the canonical space.

    The output layer starts at zero, so training begins from the canonical scene alone and learns motion on
    top; ``dx`` is forced to exactly 0 at t = 0, which makes the canonical space the scene at t = 0."""

    def __init__(self, config: DeformationConfig, aabb: Tensor):
        super().__init__()
        self.config = config
        self.register_buffer("aabb", aabb.clone().float())
        self.position_encoding = PositionalEncoding(3, config.position_frequencies, include_input=True)
        self.time_encoding = PositionalEncoding(1, config.time_frequencies, include_input=True)
        in_dim = self.position_encoding.out_dim + self.time_encoding.out_dim
        skips = (config.skip,) if 0 < config.skip < config.depth else ()
        self.mlp = MLP(in_dim, 3, config.width, config.depth, skips=skips)
        nn.init.zeros_(self.mlp.output.weight)
        nn.init.zeros_(self.mlp.output.bias)

    def forward(self, positions: Tensor, times: Tensor) -> Tensor:
        encoded = torch.cat([self.position_encoding(normalize_to_box(positions, self.aabb)),
                             encode_time(self.time_encoding, times).to(positions.dtype)], dim=-1)
        half_extent = (self.aabb[1] - self.aabb[0]) / 2  # predicted in box units, applied in world units
        offset = self.mlp(encoded) * half_extent.to(positions)
        return torch.where(times > 0, offset, torch.zeros_like(offset))


class DeformedField(RadianceField):
    """A canonical static field seen through a deformation: ``field(x, d, t) = canonical(x + dx(x, t), d)``."""

    def __init__(self, canonical: RadianceField, deformation: DeformationField):
        super().__init__()
        self.canonical, self.deformation = canonical, deformation

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> FieldOutput:
        offset = self.deformation(positions, require_times(times, "dnerf"))
        out = self.canonical(positions + offset, viewdirs)
        out.extras["deformation"] = offset
        return out

    def density(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        offset = self.deformation(positions, require_times(times, "dnerf"))
        return self.canonical.density(positions + offset)


def canonical_renderer(renderer: HierarchicalRenderer) -> HierarchicalRenderer:
    """The same renderer (shared weights) over the canonical fields of a deformation model: the scene as the
    canonical space holds it, with no deformation at all (for D-NeRF, by construction, the scene at t = 0)."""
    fields = [renderer.coarse] + ([renderer.fine] if renderer.fine is not None else [])
    if not all(isinstance(f, DeformedField) for f in fields):
        raise InputError("only deformation models (dnerf) have a canonical scene to render")
    fine = renderer.fine.canonical if renderer.fine is not None else None
    return HierarchicalRenderer(renderer.coarse.canonical, fine, renderer.num_coarse, renderer.num_fine)
