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


def composite_samples(density: Tensor, rgb: Tensor, t: Tensor, rays: RayBundle, background: Tensor | None,
                      extras: dict[str, Tensor]) -> tuple[RenderOutput, Tensor]:
    """Composite ``density [R, S]`` and ``rgb [R, S, 3]`` at ``t [R, S]``; returns the output and weights."""
    weights, _, _ = weights_from_density(density, deltas_from_t(t, rays.directions))
    result = RenderOutput(composite_rgb(weights, rgb, background), composite_depth(weights, t),
                          accumulate(weights), extras)
    return result, weights


def sample_inputs(rays: RayBundle, t: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    """Positions ``[R, S, 3]``, view directions ``[R, S, 3]`` and times ``[R, S, 1]`` (or None) of samples."""
    positions = rays.points(t)
    viewdirs = rays.viewdirs[:, None, :].expand_as(positions)
    times = None if rays.times is None else rays.times[:, None, :].expand(*t.shape, 1)
    return positions, viewdirs, times


def render_samples(field: RadianceField, rays: RayBundle, t: Tensor, background: Tensor | None
                   ) -> tuple[RenderOutput, Tensor]:
    """Query ``field`` at ``t [R, S]`` along ``rays [R]``; returns the composite and the weights ``[R, S]``."""
    out = field(*sample_inputs(rays, t))
    return composite_samples(out.density, out.rgb, t, rays, background, dict(out.extras))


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


def ray_box_interval(rays: RayBundle, aabb: Tensor) -> tuple[Tensor, Tensor]:
    """Entry and exit ``t [R, 1]`` of rays in the box ``aabb [2, 3]`` (slab method), clipped to near/far;
    rays that miss get ``t_enter >= t_exit``."""
    inverse = 1.0 / torch.where(rays.directions.abs() < 1e-12, torch.full_like(rays.directions, 1e-12),
                                rays.directions)
    t0 = (aabb[0] - rays.origins) * inverse
    t1 = (aabb[1] - rays.origins) * inverse
    t_enter = torch.minimum(t0, t1).amax(dim=-1, keepdim=True).maximum(rays.near)
    t_exit = torch.maximum(t0, t1).amin(dim=-1, keepdim=True).minimum(rays.far)
    return t_enter, t_exit


class OccupancyRenderer(nn.Module):
    """March equal world-space steps through the scene box; evaluate the field only in occupied cells.

    Samples live in a dense ``[R, S]`` layout (S = the box diagonal over the step) so compositing is the
    same vectorised code as everywhere else; unoccupied or outside samples simply have zero density.
    """

    def __init__(self, field: RadianceField, grid, steps_per_cell: float = 2.0, update_every: int = 16,
                 probe_fraction: float = 0.125, regularization_weight: float = 0.0):
        super().__init__()
        self.field, self.grid = field, grid
        self.step_size = float(grid.cell_size.min()) / steps_per_cell
        diagonal = float((grid.aabb[1] - grid.aabb[0]).norm())
        self.max_samples = int(diagonal / self.step_size) + 1
        self.update_every, self.probe_fraction = update_every, probe_fraction
        self.regularization_weight = regularization_weight

    def before_step(self, step: int) -> None:
        """Refresh the occupancy grid every ``update_every`` steps, probing a random share of its cells."""
        if step % self.update_every == 0:
            self.grid.update(self.field.density, self.step_size, self.probe_fraction)

    def regularization(self) -> Tensor | None:
        if self.regularization_weight == 0 or not hasattr(self.field, "regularization"):
            return None
        return self.regularization_weight * self.field.regularization()

    def forward(self, rays: RayBundle, randomized: bool, background: Tensor | None = None,
                generator: torch.Generator | None = None) -> RenderOutput:
        t_enter, t_exit = ray_box_interval(rays, self.grid.aabb)
        dt = self.step_size / rays.directions.norm(dim=-1, keepdim=True)  # world step -> ray parameter step
        offset = torch.rand_like(t_enter) if randomized else torch.full_like(t_enter, 0.5)
        steps = torch.arange(self.max_samples, device=t_enter.device, dtype=t_enter.dtype)
        t = t_enter + (steps + offset) * dt  # [R, S]
        positions, viewdirs, times = sample_inputs(rays, t)
        active = (t < t_exit) & self.grid.query(positions)
        density = torch.zeros(t.shape, device=t.device)
        rgb = torch.zeros(*t.shape, 3, device=t.device)
        if active.any():
            out = self.field(positions[active], viewdirs[active], None if times is None else times[active])
            density = density.masked_scatter(active, out.density.float())
            rgb = rgb.masked_scatter(active[..., None], out.rgb.float())
        extras = {"samples_per_ray": active.sum(dim=-1, keepdim=True).float()}
        return composite_samples(density, rgb, t, rays, background, extras)[0]
