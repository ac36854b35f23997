"""Renderers: turn rays into colour, depth and opacity by querying a :class:`RadianceField`.

- :func:`render_samples`: composite one set of samples ``t [R, S]`` (the shared core);
- :class:`HierarchicalRenderer`: NeRF's coarse pass on stratified samples, then a fine pass on the union of
  the coarse samples and importance samples drawn from the coarse weights (Sec. 5.2);
- :class:`models.occupancy_renderer.OccupancyRenderer` (its own module): equal steps through an occupancy
  grid's occupied cells, packed samples, early ray termination (the ``fast`` model's renderer).
Chunking for images of any size is :func:`render_chunked`.

The contract the trainer and the evaluator rely on (:class:`Renderer`): ``forward(rays [R], randomized,
background, generator) -> RenderOutput``; ``before_step(step, progress)`` before each training step (nothing by default);
``for_image(time)``, what renders the rays of one image (the renderer itself by default);
``losses(output, target) -> dict[str, Tensor]``, already weighted, whose sum is the training loss (``rgb``, the
photometric MSE, is always there). A field's regularisers come from ``RadianceField.regularizers(names)``.
"""

from __future__ import annotations

from collections.abc import Callable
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
    coarse_rgb: Tensor | None = None  # [R, 3] hierarchical sampling: the coarse pass's colour (its own loss)
    samples_per_ray: Tensor | None = None  # [R, 1] occupancy renderer: samples the field saw (sizes the batch)
    marched_per_ray: Tensor | None = None  # [R, 1] occupancy renderer: steps marched per ray, on average
    deformation_magnitude: Tensor | None = None  # [R, 1] deformation models: |dx| weighted along the ray
    # [R, 1] occupancy renderer, rendering: z-depth where the opacity reaches 1/2 (0: never), packed_median_depth
    median_depth: Tensor | None = None
    layers: dict[str, Tensor] = field(default_factory=dict)  # [R, k] per-ray outputs of layered models
    # training only: scalars over the batch's samples that a renderer's losses weight (a decomposition's entropy)
    terms: dict[str, Tensor] = field(default_factory=dict)

    PER_RAY = ("coarse_rgb", "samples_per_ray", "marched_per_ray", "deformation_magnitude", "median_depth")

    def per_ray(self) -> dict[str, Tensor]:
        """The optional per-ray outputs that are set, by name (layers included)."""
        return {**{k: getattr(self, k) for k in self.PER_RAY if getattr(self, k) is not None}, **self.layers}

    def with_per_ray(self, rgb: Tensor, depth: Tensor, opacity: Tensor, per_ray: dict[str, Tensor]) -> "RenderOutput":
        """An output of the same kind from new tensors (chunks joined, moved to another device)."""
        fixed = {k: per_ray[k] for k in self.PER_RAY if k in per_ray}
        return RenderOutput(rgb, depth, opacity, **fixed, layers={k: v for k, v in per_ray.items() if k not in fixed})


def mse(prediction: Tensor, target: Tensor) -> Tensor:
    return torch.mean((prediction - target) ** 2)


def ray_squared_errors(prediction: Tensor, target: Tensor) -> Tensor:
    """``[R]`` mean squared error over the colour channels of each ray of ``prediction, target [R, 3]``."""
    return ((prediction - target) ** 2).mean(-1)


@dataclass(frozen=True)
class LossConfig:
    """The weights of a renderer's named training losses (from the model's preset, see models.registry)."""
    rgb: float = 1.0  # photometric MSE of the rendered colour
    coarse_rgb: float = 1.0  # hierarchical sampling: the coarse pass's MSE (NeRF Eq. 6)
    # the field's regularisers by name (FastField: "tv", "time_smoothness", "time_staticness"); zero: not computed
    regularizers: dict[str, float] = field(default_factory=dict)
    # occupancy renderer: mip-NeRF 360's distortion loss (geometry.packed_distortion), per ray in world units,
    # averaged over the batch; zero: not computed
    distortion: float = 0.0


class Renderer(nn.Module):
    """What every renderer is to the trainer and the evaluator (see the module docstring)."""

    def __init__(self, loss: LossConfig | None = None):
        super().__init__()
        self.loss = loss or LossConfig()
        self.ray_patch = 1  # training rays come in squares of this many pixels a side (a loss that needs them)

    def before_step(self, step: int, progress: float = 0.0) -> None:
        """Called before training step ``step``, ``progress`` in [0, 1] of the way through training (an occupancy
        grid refreshes here, a loss weight ramps); nothing by default."""

    def for_image(self, time: float | None = None) -> Callable[..., RenderOutput]:
        """What renders the rays of one image, all at ``time`` (None: a static field), without gradients and
        with the weights as they are now, called as the renderer is: a renderer that can prepare for such a
        render returns a prepared one (the occupancy renderer, through a grid refined for the image); this
        renderer by default."""
        return self

    def losses(self, output: RenderOutput, target: Tensor, uniform: Tensor | None = None) -> dict[str, Tensor]:
        """Weighted losses by name: the photometric MSE (``rgb``), the coarse pass's, the regularisers'.
        ``uniform``: ``[R]`` bool, the rays drawn uniformly when the others were drawn by error (None: all), for a
        loss that must see the images as they are (a decomposition's static field)."""
        losses = {"rgb": self.loss.rgb * mse(output.rgb, target)}
        if "distortion" in output.terms and self.loss.distortion:
            losses["distortion"] = self.loss.distortion * output.terms["distortion"]
        if output.coarse_rgb is not None and self.loss.coarse_rgb:
            losses["coarse_rgb"] = self.loss.coarse_rgb * mse(output.coarse_rgb, target)
        weights = {name: w for name, w in self.loss.regularizers.items() if w > 0}
        if weights:
            field = self.regularized_field()
            if field is None:
                raise ValueError(f"{type(self).__name__} has no field to regularise; give it no regularizer weights")
            losses.update({name: weights[name] * value for name, value in field.regularizers(set(weights)).items()})
        return losses

    def regularized_field(self) -> RadianceField | None:
        """The field whose regularisers the losses weight (None: this renderer has none to offer)."""
        return None

    def ray_errors(self, output: RenderOutput, target: Tensor) -> Tensor:
        """``[R]`` squared error of each training ray, no gradient: what an error map draws the next batches by
        (pipeline.data.error_map); the full render's by default."""
        return ray_squared_errors(output.rgb.detach(), target)


def composite_samples(density: Tensor, rgb: Tensor, t: Tensor, rays: RayBundle, background: Tensor | None,
                      extras: dict[str, Tensor]) -> tuple[RenderOutput, Tensor]:
    """Composite ``density [R, S]`` and ``rgb [R, S, 3]`` at ``t [R, S]``; returns the output and weights.
    ``extras``: the field's per-sample outputs (a deformation's offsets ``[R, S, 3]``)."""
    weights, _, _ = weights_from_density(density, deltas_from_t(t, rays.directions))
    magnitude = None
    if "deformation" in extras:  # per-sample offsets [R, S, 3] -> the expected displacement a pixel sees [R, 1]
        magnitude = (weights * extras["deformation"].norm(dim=-1)).sum(-1, keepdim=True)
    result = RenderOutput(composite_rgb(weights, rgb, background), composite_depth(weights, t),
                          accumulate(weights), deformation_magnitude=magnitude)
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


class HierarchicalRenderer(Renderer):
    """Coarse field on ``num_coarse`` stratified samples; fine field (if any) on coarse + ``num_fine``."""

    def __init__(self, coarse: RadianceField, fine: RadianceField | None, num_coarse: int, num_fine: int,
                 loss: LossConfig | None = None):
        super().__init__(loss)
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
        fine.coarse_rgb = coarse.rgb
        return fine


def render_chunked(renderer: Callable[..., RenderOutput], rays: RayBundle, chunk: int, background: Tensor | None = None
                   ) -> RenderOutput:
    """Render rays of any batch shape ``[...]`` without gradients, ``chunk`` rays at a time (bounded memory), with
    a renderer (or what its ``for_image`` gives).
    Every output, the optional per-ray ones too (e.g. ``deformation_magnitude``), comes back shaped ``[..., k]``."""
    shape = rays.shape
    flat = rays.reshape(-1)
    parts = []
    with torch.no_grad():
        for start in range(0, flat.shape[0], chunk):
            parts.append(renderer(flat[start:start + chunk], randomized=False, background=background))
    cat = lambda tensors: torch.cat(tensors).reshape(*shape, -1)  # noqa: E731
    per_ray = [p.per_ray() for p in parts]
    return parts[0].with_per_ray(cat([p.rgb for p in parts]), cat([p.depth for p in parts]),
                                 cat([p.opacity for p in parts]), {k: cat([r[k] for r in per_ray]) for k in per_ray[0]})
