"""Renderers: turn rays into colour, depth and opacity by querying a :class:`RadianceField`.

- :func:`render_samples`: composite one set of samples ``t [R, S]`` (the shared core);
- :class:`HierarchicalRenderer`: NeRF's coarse pass on stratified samples, then a fine pass on the union of
  the coarse samples and importance samples drawn from the coarse weights (Sec. 5.2);
Chunking for images of any size is :func:`render_chunked`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from geometry import (
    RayBundle,
    accumulate,
    composite_depth,
    composite_rgb,
    deltas_from_t,
    merge_samples,
    midpoints_to_bins,
    sample_pdf,
    stratified_t,
    weights_from_density,
)
from models.field import RadianceField


@dataclass
class RenderOutput:
    rgb: Tensor  # [R, 3]
    depth: Tensor  # [R, 1] expected z-depth sum_i w_i t_i
    opacity: Tensor  # [R, 1]
    extras: dict[str, Tensor] = field(default_factory=dict)  # e.g. coarse_rgb [R, 3]; losses use them


def render_samples(field: RadianceField, rays: RayBundle, t: Tensor, background: Tensor | None
                   ) -> tuple[RenderOutput, Tensor]:
    """Query ``field`` at ``t [R, S]`` along ``rays [R]``; returns the composite and the weights ``[R, S]``."""
    positions = rays.points(t)
    viewdirs = rays.viewdirs[:, None, :].expand_as(positions)
    times = None if rays.times is None else rays.times[:, None, :].expand(*t.shape, 1)
    out = field(positions, viewdirs, times)
    weights, _, _ = weights_from_density(out.density, deltas_from_t(t, rays.directions))
    result = RenderOutput(composite_rgb(weights, out.rgb, background), composite_depth(weights, t),
                          accumulate(weights), dict(out.extras))
    return result, weights


class HierarchicalRenderer(nn.Module):
    """Coarse field on ``num_coarse`` stratified samples; fine field (if any) on coarse + ``num_fine``."""

    def __init__(self, coarse: RadianceField, fine: RadianceField | None, num_coarse: int, num_fine: int):
        super().__init__()
        self.coarse, self.fine = coarse, fine
        self.num_coarse, self.num_fine = num_coarse, num_fine

    def forward(self, rays: RayBundle, randomized: bool, background: Tensor | None = None,
                generator: torch.Generator | None = None) -> RenderOutput:
        t_coarse = stratified_t(rays.near, rays.far, self.num_coarse, randomized, generator)
        coarse, weights = render_samples(self.coarse, rays, t_coarse, background)
        if self.fine is None or self.num_fine == 0:
            return coarse
        bins = midpoints_to_bins(t_coarse, rays.near, rays.far)
        t_fine = sample_pdf(bins[..., 1:-1], weights[..., 1:-1], self.num_fine, randomized, generator)
        fine, _ = render_samples(self.fine, rays, merge_samples(t_coarse, t_fine.detach()), background)
        fine.extras["coarse_rgb"] = coarse.rgb
        return fine


def render_chunked(renderer: nn.Module, rays: RayBundle, chunk: int, background: Tensor | None = None
                   ) -> RenderOutput:
    """Render rays of any batch shape ``[...]`` without gradients, ``chunk`` rays at a time (bounded memory)."""
    shape = rays.shape
    flat = rays.reshape(-1)
    parts = []
    with torch.no_grad():
        for start in range(0, flat.shape[0], chunk):
            parts.append(renderer(flat[start:start + chunk], randomized=False, background=background))
    cat = lambda name: torch.cat([getattr(p, name) for p in parts]).reshape(*shape, -1)  # noqa: E731
    return RenderOutput(cat("rgb"), cat("depth"), cat("opacity"))
