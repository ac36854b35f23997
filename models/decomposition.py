"""Static/dynamic decomposition of a dynamic scene (D²NeRF, Wu et al. 2022, its additive blending).

Two fields share every sample: a static one, ``(sigma_s, c_s)(x, d)``, and a dynamic one,
``(sigma_d, c_d)(x, d, t)``, optionally with a shadow ``rho(x, t)`` in [0, 1] that darkens the static colour
only. Along a ray the densities add, and each field lends its own opacity:

    T_i = exp(-sum_{j<i} (sigma_s,j + sigma_d,j) delta_j)
    C   = sum_i T_i (alpha_s,i (1 - rho_i) c_s,i + alpha_d,i c_d,i) + T_N * background

with ``alpha_k = 1 - exp(-sigma_k delta)``. The background (what the ray sees past the box, D²NeRF's last
interval of 1e9) belongs to the static layer. Rendered alone, each field is a plain radiance field: the static
layer is the scene with what moves removed, the dynamic layer what moves. The per-pixel dynamic mask is the
dynamic share of the pixel's colour, ``sum_i T_i alpha_d,i``.

Nothing in the photometric loss says which field should explain a pixel; D²NeRF's regularisers do (their terms
and weights are :mod:`models.decomposition_losses`; this module is the field and the renderer that produce them):
- a skewed binary entropy on each sample's dynamic share ``w = sigma_d / (sigma_s + sigma_d)``, ``H(w^k)``: a
  sample is one or the other, not a blend; ``k > 1`` moves the entropy's peak above 1/2, so an undecided sample
  falls to the static side. Its weight ramps up exponentially over training (D²NeRF ramps it too), so the
  fields first fit the video and are then pushed apart. Ours weights each sample by what it adds to its pixel
  (``T_i alpha_i``, no gradient): averaged over every sample, as D²NeRF does, the many samples of empty space,
  easy to decide, outweighed the few at surfaces, which stayed half static, half dynamic;
- the same entropy on each pixel's mask (D²NeRF's pixel-level blend loss): a pixel is static or dynamic;
- a sparsity term on the dynamic layer's area, the mean of the mask: the dynamic field explains only what the
  static one cannot (what moves);
- with the shadow field, a penalty on the shadow it renders, ``sum_i T_i alpha_s,i rho_i^2``: a shadow only where
  the static colour needs darkening.

Five options of ours aim at a split within a CPU budget of minutes rather than D²NeRF's 100k steps
(docs/experiments.md, reports/decomposition):
- ``robust_static`` (on in the default preset, 0.9): the static field learns from its own render only, with
  RobustNeRF's trimmed loss: the rays whose error is above the batch's 0.9 quantile do not pull on it. A moving
  object is what a static field cannot fit from every view, so its rays are trimmed and the static field never
  takes it as a ghost. The full render trains the dynamic field alone (the static field's outputs detached), so
  it explains what the static field cannot: what moves (the entropy and area terms move the dynamic field
  only). Without it the static field, which learns faster,
  explained the moving sphere as a ghost smeared over the views that saw it, and the dynamic field never took it;
- ``dynamic_own_colour`` (off in the default preset): the dynamic layer seen as opaque must be the pixel
  (:func:`models.decomposition_losses.own_colour_error`). Against a bright background a fainter, darker dynamic
  layer fits a moving object's pixels as well as the opaque object does, and the area term prefers it, so the
  mask fell under its threshold inside the object; this leaves only the opaque fit. With persistence it led
  at equal steps and fell behind at equal time (docs/experiments.md, session 48);
- ``persistence`` (off in the default preset: its steps dearer): the dynamic opacity that is there at
  the sample's time *and* at another, random one (one per sample), summed along the ray whether seen or not,
  ``sum_i (1 - exp(-min(sigma_d(x, t), sigma_d(x, t')) delta))``: what the dynamic field holds at two times
  does not move, so it is pushed out of the dynamic field (the static one holds it). The own colour makes the
  dynamic layer's corrections of what few frames see opaque too; those are there at other times (nothing seen
  then says otherwise), while a moving object's place at one time is seen empty at others;
- ``static_delay`` (off): over the first part of training the static field does not learn, so the space-time
  field fits the video first, moving parts included;
- a dynamic occupancy grid (on in the default preset, from a quarter of training): the dynamic field is looked
  up only in the cells of its own grid where its opacity a step is above a threshold and counts as empty
  elsewhere. What moves fills a few per cent of a scene, so most samples need the static field alone (the
  synthetic benchmark made 1.6x the steps), and the dynamic field's haze no longer lies over the static
  field's space.
"""

from __future__ import annotations

import torch
from torch import Tensor

from geometry import RayBundle, alpha_from_density, packed_accumulate, packed_from, packed_weights
from geometry.errors import InputError
from models.decomposition_losses import (
    DecompositionLoss,
    masked_mse,
    occluding_share,
    own_colour_error,
    patch_colour_smoothness,
    ramped,
    saturated_area,
    skewed_binary_entropy,
    trim_quantile,
    trimmed_mse,
)
from models.field import FieldOutput, RadianceField, require_times, summed_regularizers
from models.occupancy import OccupancyGrid
from models.occupancy_renderer import OccupancyRenderer, Seen
from models.rendering import LossConfig, RenderOutput, ray_squared_errors


def scattered(values: Tensor, where: Tensor) -> Tensor:
    """``values [M, ...]`` at the true entries of ``where [N]`` (M of them), zeros elsewhere: ``[N, ...]``
    (differentiable in ``values``)."""
    out = values.new_zeros(where.shape + values.shape[1:])
    return out.index_put((where,), values)


class DecomposedField(RadianceField):
    """A static and a dynamic field summed (see the module docstring). As a plain field (``forward``) the colour
    is the density-weighted mix ``(sigma_s c_s' + sigma_d c_d) / (sigma_s + sigma_d)``, what any renderer
    composites the same way to first order in delta; the :class:`DecompositionRenderer` composites the parts
    exactly from ``extras``."""

    def __init__(self, static: RadianceField, dynamic: RadianceField, shadow: bool = False,
                 persistence: bool = False, dynamic_grid: OccupancyGrid | None = None):
        """``dynamic_grid``: an occupancy grid of the dynamic field alone (the union over time); where its cells
        are empty the dynamic field is not evaluated and counts as empty (``dynamic_sparse``). What moves fills
        a few per cent of a scene, so most samples need the static field only."""
        super().__init__()
        if shadow and not getattr(getattr(dynamic, "config", None), "aux_outputs", 0):
            raise ValueError("a shadow needs a dynamic field with an auxiliary output (FastFieldConfig.aux_outputs)")
        if shadow and dynamic_grid is not None:
            raise InputError("decomp's shadow darkens the static field anywhere, so the dynamic field cannot be "
                             "skipped where it is empty: set dynamic_occupancy false with the shadow")
        self.static, self.dynamic, self.shadow, self.persistence = static, dynamic, shadow, persistence
        self.dynamic_grid = dynamic_grid
        # the dynamic field is looked up only in dynamic_grid's occupied cells (the renderer turns this off early
        # in training, DecompositionLoss.dynamic_sparse_from, while the dynamic field is still finding its place)
        self.dynamic_sparse = dynamic_grid is not None
        self.static_frozen = False  # set by the renderer early in training (DecompositionLoss.static_delay)
        # set by the renderer for each training render while the static field is robust (DecompositionLoss.
        # robust_static): the total density (the renderer's transmittance and opacity) then carries the dynamic
        # field's gradient only
        self.static_apart = False

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> FieldOutput:
        times = require_times(times, "the decomposition model")
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.static_frozen):
            static = self.static(positions, viewdirs)
        dynamic, where = self._dynamic(positions, viewdirs, times)
        static_rgb = static.rgb
        extras = {"static_density": static.density, "dynamic_density": dynamic.density, "dynamic_rgb": dynamic.rgb}
        if self.shadow:
            extras["shadow"] = dynamic.extras["aux"][..., 0]
            static_rgb = static_rgb * (1 - extras["shadow"][..., None])
        extras["static_rgb"] = static_rgb
        if self.persistence and torch.is_grad_enabled():  # the dynamic density at another, random time
            extras["dynamic_density_elsewhen"] = self._density_elsewhen(positions, times, where)
        sigma_s = static.density
        if self.static_apart and torch.is_grad_enabled():
            sigma_s, static_rgb = sigma_s.detach(), static_rgb.detach()
        density = sigma_s + dynamic.density
        mix = (sigma_s[..., None] * static_rgb + dynamic.density[..., None] * dynamic.rgb) / \
            density.clamp(min=1e-10)[..., None]
        return FieldOutput(density=density, rgb=mix, extras=extras)

    def density(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        return self.density_and_static(positions, times)[0]

    def density_and_static(self, positions: Tensor, times: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The total density ``[...]`` and the static field's alone ``[..., 1]`` (a training step's density pass
        keeps the second to find the samples the static field's own render sees, see
        :meth:`DecompositionRenderer._trained_samples`)."""
        static = self.static.density(positions)
        if not self.dynamic_sparse:
            return static + self.dynamic.density(positions, times), static[..., None]
        where = self.dynamic_grid.query(positions, times)
        dynamic = self.dynamic.density(positions[where], None if times is None else times[where])
        return static.index_put((where,), dynamic, accumulate=True), static[..., None]

    def _dynamic(self, positions: Tensor, viewdirs: Tensor, times: Tensor) -> tuple[FieldOutput, Tensor | None]:
        """The dynamic field at ``positions [N, 3]``, and where it was looked up (``[N]`` bool, None: everywhere);
        with ``dynamic_sparse`` only inside its grid's occupied cells, empty (density and colour 0) elsewhere."""
        if not self.dynamic_sparse:
            return self.dynamic(positions, viewdirs, times), None
        where = self.dynamic_grid.query(positions, times)
        inside = self.dynamic(positions[where], viewdirs[where], times[where])
        return FieldOutput(density=scattered(inside.density, where), rgb=scattered(inside.rgb, where),
                           extras={name: scattered(value, where) for name, value in inside.extras.items()}), where

    def _density_elsewhen(self, positions: Tensor, times: Tensor, where: Tensor | None) -> Tensor:
        """The dynamic density ``[N]`` at a random time of the clip, one per sample (the persistence term's). Where
        the dynamic field counts as empty at the sample's own time (``where`` False) it is 0 without a lookup: the
        term takes the smaller of the two densities, 0 there either way."""
        other = torch.rand_like(times)
        if where is None:
            return self.dynamic.density(positions, other)
        return scattered(self.dynamic.density(positions[where], other[where]), where)

    def before_step(self, progress: float) -> None:
        self.static.before_step(progress)
        self.dynamic.before_step(progress)

    def regularizers(self, names: set[str]) -> dict[str, Tensor]:
        return summed_regularizers((self.static, self.dynamic), names)


class DecompositionRenderer(OccupancyRenderer):
    """The occupancy renderer over a :class:`DecomposedField`: one grid (the union of both fields' densities),
    one march, the parts composited as D²NeRF's additive blending; the per-ray ``mask`` layer."""

    def __init__(self, field: DecomposedField, grid: OccupancyGrid, decomposition: DecompositionLoss,
                 steps_per_cell: float = 2.0, loss: LossConfig | None = None, **kwargs):
        super().__init__(field, grid, steps_per_cell, loss=loss, **kwargs)
        self.decomposition = decomposition
        if decomposition.robust_static > 0:
            self.ray_patch = decomposition.robust_patch
        self.progress = 0.0

    def before_step(self, step: int, progress: float = 0.0) -> None:
        super().before_step(step, progress)
        self.progress = progress
        self.field.static_frozen = progress < self.decomposition.static_delay
        grid = self.field.dynamic_grid
        if grid is not None:
            if self.update_every and step % self.update_every == 0:  # probed with the dynamic density alone
                grid.update(self.field.dynamic.density, self.step_size, self.probe_fraction)
            self.field.dynamic_sparse = progress >= self.decomposition.dynamic_sparse_from

    def forward(self, rays: RayBundle, randomized: bool, background: Tensor | None = None,
                generator: torch.Generator | None = None, grid: OccupancyGrid | None = None) -> RenderOutput:
        d = self.decomposition
        self.field.static_apart = torch.is_grad_enabled() and d.robust_static > 0 and self.progress < d.robust_until
        out = super().forward(rays, randomized, background, generator, grid)
        if background is not None and "static_alone_rgb" in out.layers:  # the static field's own render's too
            out.layers["static_alone_rgb"] = out.layers["static_alone_rgb"] + \
                (1.0 - out.layers["static_alone_opacity"]) * background.to(out.rgb)
        return out

    def _static_alone_trained(self) -> bool:
        """Whether this training step's pass with gradients also sees the samples the static field's own render
        weighs (``train_min_weight`` > 0 while the static field learns from its own render)."""
        return self.train_min_weight > 0 and self.field.static_apart

    def _density_pass_features(self, rays: RayBundle):
        """In training while the static field learns from its own render, with ``train_min_weight``: the static
        density of every sample (:meth:`DecomposedField.density_and_static`); else none (no plane features are
        handed over)."""
        if torch.is_grad_enabled():
            return self.field.density_and_static if self._static_alone_trained() else None
        return super()._density_pass_features(rays)

    def _trained_samples(self, weights: Tensor, transmittance: Tensor, ray_ids: Tensor, features: Tensor | None
                         ) -> Tensor:
        """Those of the full render's weights above ``train_min_weight``, and while the static field learns from
        its own render, those its own weights put above it too: behind what moves, the full render's weights are
        small where the static field's own render sees the background it must learn."""
        keep = super()._trained_samples(weights, transmittance, ray_ids, features)
        if features is None or not self._static_alone_trained():
            return keep
        static = features.source[features.order][:, 0]  # the density pass's Reordered static densities
        alone, _, _ = packed_weights(static, torch.full_like(weights, self.step_size), ray_ids)
        return keep | (alone > self.train_min_weight)

    def _known_inputs(self, features: Tensor) -> dict[str, Tensor]:
        return {}  # the density pass's features here are the static densities, not plane features

    def jitter_scale(self) -> float:
        """The jitter term's spread (world units): one cell of the dynamic field's finest level, or of the
        renderer's grid for a dynamic field without levels."""
        extent = float((self.grid.aabb[1] - self.grid.aabb[0]).max())
        resolutions = getattr(getattr(self.field.dynamic, "config", None), "resolutions", None)
        return extent / (max(resolutions) if resolutions else self.grid.resolution)

    def colour_jitter(self, dynamic_rgb: Tensor, weights_d: Tensor, seen: Seen, num_rays: int) -> Tensor:
        """The batch's mean over rays of ``sum_i w_d,i |c_d(x_i) - c_d(x_i + e_i)|^2`` (summed over channels),
        ``e_i`` Gaussian at :meth:`jitter_scale`, the weights held fixed; only the samples whose dynamic weight
        exceeds 1e-4 are looked up again (``dynamic_rgb [M, 3]``, ``weights_d [M]`` of the ``seen`` samples of a
        training render)."""
        positions, viewdirs, times = seen.inputs
        ray_ids = seen.ray_ids
        where = weights_d.detach() > 1e-4
        if not bool(where.any()):
            return dynamic_rgb.sum() * 0.0
        jittered = positions[where] + torch.randn_like(positions[where]) * self.jitter_scale()
        moved = self.field.dynamic(jittered, viewdirs[where], times[where]).rgb.float()
        squared = (dynamic_rgb[where] - moved).square().sum(-1)
        return packed_accumulate(weights_d[where].detach() * squared, ray_ids[where], num_rays).mean()

    def occludes(self, sigma_s: Tensor, weights_d: Tensor, mask: Tensor, seen: Seen, num_rays: int) -> Tensor:
        """:func:`occluding_share` of a training render's rays ``[R, 1]`` (no gradient): the static field's own
        weights on the ``seen`` samples, a sample behind the dynamic layer where it lies beyond the layer's mean
        point (``sum_i w_d,i x_i / m``) along the view direction by ``dynamic_own_colour_margin`` grid cells."""
        with torch.no_grad():
            positions, viewdirs, _ = seen.inputs
            alone, _, _ = packed_weights(sigma_s.detach(), torch.full_like(sigma_s, seen.step), seen.ray_ids)
            point = packed_accumulate(weights_d, seen.ray_ids, num_rays, positions.float()) / mask.clamp(min=1e-6)
            beyond = ((positions.float() - point[seen.ray_ids]) * viewdirs.float()).sum(-1)
            cell = float((self.grid.aabb[1] - self.grid.aabb[0]).max()) / self.grid.resolution
            return occluding_share(alone, beyond > self.decomposition.dynamic_own_colour_margin * cell,
                                   seen.ray_ids, num_rays)

    def shade(self, out: FieldOutput, seen: Seen, num_rays: int
              ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        extras = out.extras
        sigma_s, sigma_d = extras["static_density"].float(), extras["dynamic_density"].float()
        static_rgb = extras["static_rgb"].float()
        delta = torch.full_like(sigma_s, seen.step)
        transmittance, layers, terms = seen.transmittance, {}, {}
        sigma_s_trained = sigma_s  # the static density before the robust static field's detach below
        if torch.is_grad_enabled() and self.field.static_apart:
            # the static field learns from its own render alone (losses), the full render trains the dynamic one:
            # the field's total density already held the static part detached, so ``transmittance`` does too
            weights_alone, _, _ = packed_weights(sigma_s, delta, seen.ray_ids)
            layers["static_alone_rgb"] = packed_accumulate(weights_alone, seen.ray_ids, num_rays, static_rgb)
            layers["static_alone_opacity"] = packed_accumulate(weights_alone, seen.ray_ids, num_rays)
            if self.loss.distortion:  # the total density's distortion trains the dynamic field only here
                terms["static_distortion"] = self.distortion(weights_alone, seen, num_rays)
            sigma_s, static_rgb = sigma_s.detach(), static_rgb.detach()
        weights_s = transmittance * alpha_from_density(sigma_s, delta)
        weights_d = transmittance * alpha_from_density(sigma_d, delta)
        rgb = packed_accumulate(weights_s, seen.ray_ids, num_rays, static_rgb)
        sample_dynamic_rgb = extras["dynamic_rgb"].float()
        dynamic_rgb = packed_accumulate(weights_d, seen.ray_ids, num_rays, sample_dynamic_rgb)
        rgb = rgb + dynamic_rgb
        mask = packed_accumulate(weights_d, seen.ray_ids, num_rays)
        if torch.is_grad_enabled():
            if self.decomposition.dynamic_colour_smoothness > 0:
                terms["dynamic_colour_smoothness"] = patch_colour_smoothness(dynamic_rgb, mask, self.ray_patch)
            if self.decomposition.dynamic_own_colour > 0:  # scored against the pixels in losses(); the weights
                # held fixed: the term teaches the dynamic colour, never where (or how faint) the layer is
                layers["dynamic_premultiplied"] = packed_accumulate(weights_d.detach(), seen.ray_ids, num_rays,
                                                                    sample_dynamic_rgb)
                if self.decomposition.dynamic_own_colour_margin > 0:
                    layers["dynamic_occludes"] = self.occludes(sigma_s_trained, weights_d, mask, seen, num_rays)
            if self.decomposition.dynamic_colour_jitter > 0:
                terms["dynamic_colour_jitter"] = self.colour_jitter(sample_dynamic_rgb, weights_d, seen, num_rays)
            share = sigma_d / (sigma_s + sigma_d).clamp(min=1e-10)
            entropy = skewed_binary_entropy(share, self.decomposition.entropy_skew)
            # weighted by what each sample adds to its pixel: empty space, where either field is free to be
            # anything, does not dilute the term at the surfaces that are seen
            terms["entropy"] = packed_accumulate(seen.weights.detach() * entropy, seen.ray_ids, num_rays).mean()
            terms["mask_entropy"] = skewed_binary_entropy(mask.clamp(0, 1), self.decomposition.pixel_entropy_skew).mean()
            if self.decomposition.veil > 0:
                shown_behind = packed_from(weights_d.detach(), seen.ray_ids, num_rays)
                veil = transmittance.detach() * alpha_from_density(sigma_s_trained, delta) * shown_behind
                terms["veil"] = packed_accumulate(veil, seen.ray_ids, num_rays).mean()
            terms["dynamic_area"] = saturated_area(mask, self.decomposition.dynamic_area_saturation)
            if "dynamic_density_elsewhen" in extras:  # what the dynamic field holds at both times is static
                persistent = alpha_from_density(torch.minimum(sigma_d, extras["dynamic_density_elsewhen"].float()), delta)
                terms["persistence"] = packed_accumulate(persistent, seen.ray_ids, num_rays).mean()
            if "shadow" in extras:
                terms["shadow"] = packed_accumulate(weights_s, seen.ray_ids, num_rays,
                                                    extras["shadow"].float()[:, None] ** 2).mean()
        return rgb, {"mask": mask, **layers}, terms

    def losses(self, output: RenderOutput, target: Tensor, uniform: Tensor | None = None) -> dict[str, Tensor]:
        """The full render's losses and the decomposition's; the static field's own loss sees the ``uniform``
        rays only: the rays drawn by error are the moving object's first (its error is the static layer's), and
        with them the static field, shown the object in more rays than its trim drops, takes it as a ghost."""
        losses = super().losses(output, target)
        d = self.decomposition
        if "static_alone_rgb" in output.layers:
            kept = slice(None) if uniform is None else uniform
            static_rgb, static_target = output.layers["static_alone_rgb"][kept], target[kept]
            if self.progress < d.robust_release:
                losses["static_robust"] = trimmed_mse(static_rgb, static_target, trim_quantile(d, self.progress),
                                                      self.ray_patch, d.robust_share)
            else:  # released: every ray teaches the static field, as much as the dynamic field does not cover it
                losses["static_robust"] = masked_mse(static_rgb, static_target,
                                                     output.layers["mask"][kept].detach())
        if d.dynamic_own_colour > 0 and "dynamic_premultiplied" in output.layers and \
                self.progress >= d.dynamic_own_colour_from:
            losses["dynamic_own_colour"] = d.dynamic_own_colour * own_colour_error(
                output.layers["dynamic_premultiplied"], output.layers["mask"], target, d.dynamic_own_colour_power,
                output.layers.get("dynamic_occludes"))
        area = d.dynamic_area if self.progress < d.dynamic_area_until else 0.0
        weights = {"entropy": ramped(d.entropy, d.entropy_ramp, self.progress), "dynamic_area": area,
                   "shadow": d.shadow, "persistence": d.persistence,
                   "dynamic_colour_smoothness": d.dynamic_colour_smoothness,
                   "dynamic_colour_jitter": d.dynamic_colour_jitter,
                   "mask_entropy": ramped(d.mask_entropy, d.entropy_ramp, self.progress),
                   "static_distortion": self.loss.distortion,
                   "veil": d.veil if self.progress >= d.veil_from else 0.0}
        losses.update({name: weights[name] * value for name, value in output.terms.items()
                       if weights.get(name, 0) > 0})
        return losses

    def ray_errors(self, output: RenderOutput, target: Tensor) -> Tensor:
        """The static field's own render's error while it learns from it (robust_static): what it cannot explain,
        the moving object first, is where the batches lean, and so what the dynamic field sees most."""
        return ray_squared_errors(output.layers.get("static_alone_rgb", output.rgb).detach(), target)
