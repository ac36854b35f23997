"""The occupancy renderer (the plane models' renderer): equal world-space steps through an occupancy grid's
occupied cells (:mod:`models.occupancy`), walked by :mod:`models.march`'s steppers, packed samples, early ray
termination, and a grid refined for each rendered image's time. It keeps :mod:`models.rendering`'s contract
(:class:`models.rendering.Renderer`)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from geometry import (
    RayBundle,
    packed_accumulate,
    packed_distortion,
    packed_median_depth,
    packed_weights,
    ray_box_interval,
)
from geometry.errors import InputError
from models import fused
from models.exposure import TimeExposure
from models.field import FieldOutput, RadianceField
from models.march import KernelSteps, MarchSettings, MarchValues, RayPath, Reordered, Stopping, TensorSteps
from models.occupancy import OccupancyGrid
from models.rendering import LossConfig, Renderer, RenderOutput


class OccupancyRenderer(Renderer):
    """March equal world-space steps through the scene box; evaluate the field only in occupied cells.

    Samples are packed (a flat list sorted by ray, see :func:`geometry.packed_weights`), so empty space costs
    nothing past the grid lookup, and blocks of steps far from any occupied cell (a coarse grid of the same
    occupancy) are passed over without looking at their steps; the samples are exactly a step-by-step march's.
    With ``early_stop > 0`` a first pass without gradients evaluates only the density and drops samples behind
    which the ray is already opaque (transmittance below ``early_stop``, nerfacc's ``early_stop_eps``).
    Training then runs the full field, with gradients, on the rest; rendering keeps the first pass's weights and
    runs the field only where a weight exceeds ``early_stop`` (for colour).
    """

    def __init__(self, field: RadianceField, grid, steps_per_cell: float = 2.0, update_every: int = 16,
                 probe_fraction: float = 0.125, loss: LossConfig | None = None, early_stop: float = 1e-4,
                 segment: int = 32, skip_factor: int = 4, train_min_weight: float = 0.0, exposure_cells: int = 0,
                 render_steps_per_cell: float | None = None):
        """``exposure_cells`` > 1: a video's exposure drift corrected in every render at a time
        (:class:`models.exposure.TimeExposure`, that many time cells); 0: none. ``render_steps_per_cell``: the
        steps a cell of a render (a forward without gradients: eval, render-orbit, the viewer, export) when it
        differs from training's ``steps_per_cell`` (None: the same)."""
        super().__init__(loss)
        self.field, self.grid = field, grid
        self.exposure = TimeExposure(exposure_cells) if exposure_cells else None
        # training with early stopping: the pass with gradients sees only the samples whose weight in the density
        # pass exceeds this (0: every sample the ray still sees, transmittance above early_stop). Why it loses
        # nothing: with density exp(raw), |d colour / d raw_i| <= 2 w_i and d colour / d c_i = w_i, so a sample's
        # whole gradient is bounded by its weight, and most samples a ray still sees lie in empty space with
        # weights far below 1e-4 (a late standup step: 81 % of them)
        self.train_min_weight = train_min_weight
        self.step_size = float(grid.cell_size.min()) / steps_per_cell
        # A render marches at its own step: training's samples sit at a random offset along each ray's steps, so
        # the field learns to be right on average over where they fall, and one render at that step (offsets
        # at the middle of each step) is one draw of that; a finer step integrates closer to the average
        # (docs/experiments.md, session 45: on val 3 steps a cell against 2 +0.06-0.12 dB, 1.25x the time)
        self.render_step_size = float(grid.cell_size.min()) / (render_steps_per_cell or steps_per_cell)
        self.diagonal = float((grid.aabb[1] - grid.aabb[0]).norm())
        self.max_samples = self.samples_at_most(self.step_size)
        self.update_every, self.probe_fraction = update_every, probe_fraction
        self.early_stop, self.segment = early_stop, segment
        # rendering: shade from the density pass's features when the field offers them (False: a second lookup)
        self.shade_from_density_pass = True
        # training: the pass with gradients takes the density pass's plane features where the field offers them
        # and the fused kernel serves its planes (False: a second lookup; the same numbers either way)
        self.reuse_encoding = True
        # empty-space skipping on a coarse grid of skip_factor^3-cell blocks (0: off, every step is looked up).
        # A block of steps is skipped when the coarse grid is empty at its middle: safe while half a block
        # (block / 2 steps) is at most skip_factor cells, so `block` is kept to half that, and it divides `segment`
        # so that the samples (and the early stopping) are exactly those of a step-by-step march.
        self.skip_factor, self.skip_block = skip_factor, 1
        while skip_factor and self.skip_block * 2 <= skip_factor * steps_per_cell and segment % (self.skip_block * 2) == 0:
            self.skip_block *= 2
        # the compiled march (models.fused.march) where it can run, else the tensor one; a ray keeps at most
        # round_samples samples a round before its density is looked at
        self.use_kernel, self.round_samples = True, 16
        # rendering with early stopping: a kernel round ends this many samples after the grid's densities predict
        # the ray's stop (models.march.KernelSteps; None: each round keeps round_samples). Not in training, where
        # the rounds it adds cost more than the samples it saves (bench/step_profile.py on jumpingjacks: 217 ms a
        # step against 201, 12 % fewer samples marched); a render gains 1.03-1.12x (bench/render_speed.py)
        self.predict_slack: int | None = 4
        # for_image: march through the grid refined for the image's time (OccupancyGrid.refined)
        self.refine_images = True
        # rendering: the samples shaded (the colour MLP run) are those whose weight exceeds this
        self.shade_min_weight = early_stop
        # rendering: also the depth where each ray's opacity reaches 1/2 (RenderOutput.median_depth), for a mesh
        # or point cloud (vidnerf export turns it on); off elsewhere: 1-3 % of a lego render's time
        self.render_median_depth = False

    @property
    def render_steps_per_cell(self) -> float:
        """The steps a grid cell a render marches (``vidnerf eval --render-steps-per-cell`` sets it)."""
        return float(self.grid.cell_size.min()) / self.render_step_size

    @render_steps_per_cell.setter
    def render_steps_per_cell(self, value: float) -> None:
        if not value > 0:
            raise InputError(f"the render steps a cell must be positive, got {value}")
        self.render_step_size = float(self.grid.cell_size.min()) / float(value)

    def samples_at_most(self, step: float) -> int:
        """The most samples a ray marches at ``step``: the grid box's diagonal over it."""
        return int(self.diagonal / step) + 1

    def marching_step(self) -> float:
        """The step a forward starting now marches at: training's with gradients, else the render's."""
        return self.step_size if torch.is_grad_enabled() else self.render_step_size

    def for_image(self, time: float | None = None) -> Callable[..., RenderOutput]:
        """At a ``time``, this renderer marching through its grid refined for it (:meth:`OccupancyGrid.refined`:
        twice the resolution, the cells empty at that time dropped), probed here from the field as it is now: a
        subset of the samples, without those whose opacity is below what a render shades (``early_stop``) where
        the probes saw nothing; about a third of them in a jumpingjacks render. A static render (None) keeps the
        trained grid: refined, lego's kept 99.6 % of its cells, and the probes cost 5 % of a render."""
        grid = self.image_grid(time)
        return self if grid is self.grid else functools.partial(self, grid=grid)

    def image_grid(self, time: float | None = None) -> OccupancyGrid:
        """The grid a render at ``time`` marches (:meth:`for_image`): refined for it, or the trained grid."""
        if not self.refine_images or time is None:
            return self.grid
        with torch.no_grad():
            return self.grid.refined(self.field.density, self.render_step_size, self.early_stop, time)

    def _march_settings(self, grid) -> MarchSettings:
        """This renderer's march settings for ``grid``: on a finer grid than its own, coarse blocks of as many
        more cells, as large in the world (so the steps skipped are as safely empty)."""
        if grid.resolution == self.grid.resolution:
            return self
        return MarchValues(self.segment, self.skip_factor * grid.resolution // self.grid.resolution, self.skip_block,
                           self.round_samples)

    def before_step(self, step: int, progress: float = 0.0) -> None:
        """The field's own schedule, then refresh the occupancy grid every ``update_every`` steps (never if 0),
        probing a share of its cells."""
        self.field.before_step(progress)
        if self.update_every and step % self.update_every == 0:
            self.grid.update(self.field.density, self.step_size, self.probe_fraction)

    def regularized_field(self) -> RadianceField:
        return self.field

    def over(self, field: RadianceField, own_grid: bool) -> "OccupancyRenderer":
        """A renderer like this one (step, early stopping, skipping; never refreshed) over another ``field``
        sharing its weights: through this renderer's grid, or with ``own_grid`` through a time-independent
        grid probed once from ``field``'s density, for a field whose content lies elsewhere (a canonical space,
        a space-only render)."""
        grid = self.grid
        if own_grid:
            grid = type(grid)(grid.aabb, grid.resolution, grid.decay, grid.threshold, grid.dilate).to(grid.aabb.device)
            grid.update(lambda points, times: field.density(points), self.step_size)
        cell = float(grid.cell_size.min())
        renderer = OccupancyRenderer(field, grid, cell / self.step_size, update_every=0, early_stop=self.early_stop,
                                     segment=self.segment, skip_factor=self.skip_factor,
                                     render_steps_per_cell=cell / self.render_step_size)
        renderer.exposure = self.exposure  # the camera's exposure is every layer's
        return renderer

    def march(self, rays: RayBundle, randomized: bool, keep: Callable | None = None, grid: OccupancyGrid | None = None,
              step: float | None = None) -> tuple[Tensor, Tensor, Tensor | None, Reordered | None]:
        """Packed samples in occupied cells, ``ray_ids [M]`` (sorted by ray, then along it) and ``t [M]``, and
        with ``early_stop > 0`` their densities ``[M]`` from a pass without gradients; with ``keep`` (and early
        stopping), the field's method that gives that pass's density and per-sample features (``[M, F]``:
        ``field.density_and_geometry``, ``field.density_and_encoding``), also those features, gathered in the
        samples' order only for the rows selected from them; else None.

        ``step``: the world step between samples (None: :meth:`marching_step`).
        Rays march in rounds (``models.march``: :class:`KernelSteps` on the CPU, else :class:`TensorSteps`);
        with ``early_stop`` a ray stops marching once its transmittance falls below it, so the inside of a solid
        object is never sampled. Either stepper gives every sample a later pass keeps (transmittance above
        ``early_stop``)."""
        grid = self.grid if grid is None else grid
        step = self.marching_step() if step is None else step
        t_enter, t_exit = ray_box_interval(rays, grid.occupied_aabb)  # nothing to sample outside it
        dt = (step / rays.directions.norm(dim=-1, keepdim=True))[:, 0]  # world step -> ray parameter
        t_enter, t_exit = t_enter[:, 0], t_exit[:, 0]
        if not randomized:
            offset = torch.full_like(t_enter, 0.5)
        else:
            offset = torch.rand_like(t_enter) if rays.jitter is None else rays.jitter[:, 0].to(t_enter)
        span = ((t_exit - t_enter) / dt).clamp(min=0)
        total = min(int(span.max().ceil()) if span.numel() else 0, self.samples_at_most(step))
        path = RayPath(rays, t_enter, t_exit, dt, offset, total)
        optical_depth = torch.zeros_like(t_enter, dtype=torch.float64)
        stop_depth = -math.log(self.early_stop) if self.early_stop > 0 else math.inf
        stepper = KernelSteps if self.use_kernel and fused.march_usable(t_enter) else TensorSteps
        predict = self.early_stop > 0 and self.predict_slack is not None and not torch.is_grad_enabled()
        stopping = Stopping(optical_depth, stop_depth, step, self.predict_slack) if predict else None
        steps = stepper(path, grid, self._march_settings(grid), stopping)
        ids, ts, sigmas, kept = [], [], [], []
        while (found := steps.next()) is not None:
            rows, t, points = found
            ids.append(rows)
            ts.append(t)
            if self.early_stop > 0:
                with torch.no_grad():
                    sample_times = None if rays.times is None else rays.times[rows]
                    if keep is not None:
                        sigma, sample_features = keep(points, sample_times)
                        kept.append(sample_features)
                    else:
                        sigma = self.field.density(points, sample_times)
                    sigma = sigma.float()
                sigmas.append(sigma)
                optical_depth.index_add_(0, rows, (sigma * step).double())
                steps.stop(optical_depth >= stop_depth)
        ray_ids, t = torch.cat(ids) if ids else t_enter.new_zeros(0, dtype=torch.long), \
            torch.cat(ts) if ts else t_enter.new_zeros(0)
        order = torch.sort(ray_ids, stable=True).indices  # rounds were appended in order along each ray
        ray_ids, t = ray_ids[order], t[order]
        sigma = (torch.cat(sigmas)[order] if sigmas else t) if self.early_stop > 0 else None
        features = Reordered(torch.cat(kept), order) if kept else None
        return ray_ids, t, sigma, features

    def _inputs(self, rays: RayBundle, ray_ids: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        positions = rays.origins[ray_ids] + t[:, None] * rays.directions[ray_ids]
        times = None if rays.times is None else rays.times[ray_ids]
        return positions, rays.viewdirs[ray_ids], times

    def forward(self, rays: RayBundle, randomized: bool, background: Tensor | None = None,
                generator: torch.Generator | None = None, grid: OccupancyGrid | None = None) -> RenderOutput:
        """``grid``: march through it instead of the trained grid (a render's refined one, :meth:`for_image`)."""
        with fused.same_planes():  # no optimizer step within a forward: the kernel copies each plane once
            return self._forward(rays, randomized, background, grid)

    def _forward(self, rays: RayBundle, randomized: bool, background: Tensor | None, grid: OccupancyGrid | None
                 ) -> RenderOutput:
        num_rays, step = rays.shape[0], self.marching_step()
        # rendering with early stopping: the density pass's features shade the samples that count, when the
        # field can hand them over (one plane lookup a sample instead of two)
        ray_ids, t, sigma, features = self.march(rays, randomized, keep=self._density_pass_features(rays), grid=grid,
                                                 step=step)
        marched = ray_ids.shape[0]
        median = None
        if sigma is not None:
            weights, transmittance, alpha = packed_weights(sigma, torch.full_like(t, step), ray_ids)
            if self.render_median_depth and not torch.is_grad_enabled():  # a render for a mesh or point cloud
                dt = (step / rays.directions.norm(dim=-1))[ray_ids]
                median = packed_median_depth(t, dt, transmittance, alpha, ray_ids, num_rays)
        if sigma is None or torch.is_grad_enabled():
            # training: the full field with gradients, on the samples the ray still sees (T > early_stop) or, with
            # train_min_weight, on those that carry weight; given the density pass's plane features where it kept them
            known = {}
            if sigma is not None:
                keep = self._trained_samples(weights, transmittance, ray_ids, features)
                ray_ids, t = ray_ids[keep], t[keep]
                if features is not None:
                    known = self._known_inputs(features[keep])
            inputs = self._inputs(rays, ray_ids, t)
            out = self.field(*inputs, **known)
            weights, transmittance, _ = packed_weights(out.density.float(), torch.full_like(t, step), ray_ids)
            distances = t * rays.directions.norm(dim=-1)[ray_ids] if self.loss.distortion else None
            seen = Seen(ray_ids, weights, transmittance, step, distances, inputs)
        else:  # rendering: colour only where a sample contributes; the weights are the first pass's
            if self.early_stop > 0:  # none past a ray's stop: how far its last round went is not the ray's
                weights = weights.where(transmittance > self.early_stop, 0.0)
            keep = weights > self.shade_min_weight
            if features is not None:
                out = self.field.from_geometry(sigma[keep], features[keep], rays.viewdirs[ray_ids[keep]])
            else:
                out = self.field(*self._inputs(rays, ray_ids[keep], t[keep]))
            seen = Seen(ray_ids[keep], weights[keep], transmittance[keep], step)
        rgb, layers, terms = self.shade(out, seen, num_rays)
        if torch.is_grad_enabled() and self.loss.distortion:
            terms["distortion"] = self.distortion(seen.weights, seen, num_rays)
        counts = torch.bincount(seen.ray_ids, minlength=num_rays)
        opacity = packed_accumulate(weights, ray_ids, num_rays)
        if self.exposure is not None and rays.times is not None:  # the colours as the camera saw them then
            rgb, layers = self.exposure(rgb, rays.times, opacity), self._exposed_layers(layers, rays.times, opacity)
        if background is not None:
            rgb = rgb + (1.0 - opacity) * background.to(rgb)
        depth = packed_accumulate(weights, ray_ids, num_rays, t[:, None])
        magnitude = None
        if "deformation" in out.extras:  # the expected displacement a pixel sees [R, 1], as composite_samples
            magnitude = packed_accumulate(seen.weights, seen.ray_ids, num_rays,
                                          out.extras["deformation"].norm(dim=-1, keepdim=True))
        return RenderOutput(rgb, depth, opacity, samples_per_ray=counts.float()[:, None],
                            marched_per_ray=torch.full((num_rays, 1), marched / max(num_rays, 1), device=t.device),
                            deformation_magnitude=magnitude, median_depth=median, layers=layers, terms=terms)

    def _exposed_layers(self, layers: dict[str, Tensor], times: Tensor, opacity: Tensor) -> dict[str, Tensor]:
        """The colour layers (``X_rgb``, each with its own ``X_opacity`` or the ray's) as the camera saw them."""
        return {name: self.exposure(value, times, layers.get(name[:-4] + "_opacity", opacity))
                if name.endswith("_rgb") else value for name, value in layers.items()}

    def _trained_samples(self, weights: Tensor, transmittance: Tensor, ray_ids: Tensor, features: Tensor | None
                         ) -> Tensor:
        """Which of the density pass's samples ``[M]`` the pass with gradients sees (bool ``[M]``): with
        ``train_min_weight``, those whose weight exceeds it; else every sample the ray still sees."""
        if self.train_min_weight > 0:
            return weights > self.train_min_weight
        return transmittance > self.early_stop

    def _known_inputs(self, features: Tensor) -> dict[str, Tensor]:
        """The field's keyword inputs for the pass with gradients from the density pass's kept ``features``: the
        plane features (``forward(..., encoding=)``)."""
        return {"encoding": features}

    def _density_pass_features(self, rays: RayBundle) -> Callable | None:
        """The field's method whose features the density pass keeps for the pass after it, or None: in a render
        the geometry features the colour reads (``from_geometry``), in training the plane features the pass with
        gradients takes (``forward(..., encoding=)``), where the fused kernel gives their gradient."""
        if self.early_stop <= 0:
            return None
        if not torch.is_grad_enabled():
            return self.field.density_and_geometry if self.shade_from_density_pass and \
                hasattr(self.field, "from_geometry") else None
        return self.field.density_and_encoding if self.reuse_encoding and \
            hasattr(self.field, "density_and_encoding") and fused.march_usable(rays.origins) else None

    def distortion(self, weights: Tensor, seen: "Seen", num_rays: int) -> Tensor:
        """The batch's mean distortion loss of ``weights [M]`` at the ``seen`` samples (training only)."""
        return packed_distortion(weights, seen.distances, seen.step, seen.ray_ids, num_rays).mean()

    def shade(self, out: FieldOutput, seen: "Seen", num_rays: int
              ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """The colour ``[R, 3]`` (before the background) from the field's output at the ``seen`` samples, with
        any per-ray layers ``[R, k]`` and training terms (scalars) a subclass adds; here the plain composite."""
        return packed_accumulate(seen.weights, seen.ray_ids, num_rays, out.rgb.float()), {}, {}


@dataclass
class Seen:
    """The packed samples the field was evaluated at: ``ray_ids [M]``, their ``weights [M]`` and
    ``transmittance [M]`` (of the total density), the world ``step`` between them, in training with the
    distortion loss their world ``distances [M]`` along the ray, and in training the field's ``inputs``
    (positions ``[M, 3]``, view directions ``[M, 3]``, times ``[M, 1]`` or None) for a term that looks the field
    up again near them."""
    ray_ids: Tensor
    weights: Tensor
    transmittance: Tensor
    step: float
    distances: Tensor | None = None
    inputs: tuple[Tensor, Tensor, Tensor | None] | None = None
