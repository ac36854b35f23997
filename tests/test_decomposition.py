"""The static/dynamic decomposition (models.decomposition): compositing against a slow reference and the
single-field formula, each loss at known values, the mask metrics, the layers, and the ground truth synth writes."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from geometry import InputError, RayBundle, packed_weights
from models.decomposition import DecomposedField, DecompositionRenderer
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
from models.field import FieldOutput, RadianceField
from models.layers import SpaceOnlyField, layer_renderer, layers_of
from models.occupancy import OccupancyGrid
from models.occupancy_renderer import OccupancyRenderer
from models.registry import ModelConfig, build_model
from pipeline.metrics import mask_scores

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


class BlobField(RadianceField):
    """Density ``scale * exp(-|x - centre|^2 / 0.2)`` (times ``1 + t`` when ``moving``), a constant colour."""

    def __init__(self, centre, scale: float, colour, moving: bool = False):
        super().__init__()
        self.centre, self.scale, self.colour, self.moving = torch.tensor(centre), scale, torch.tensor(colour), moving

    def forward(self, positions, viewdirs, times=None) -> FieldOutput:
        density = self.density(positions, times)
        return FieldOutput(density, self.colour.expand(*positions.shape[:-1], 3))

    def density(self, positions, times=None):
        d = self.scale * torch.exp(-((positions - self.centre) ** 2).sum(-1) / 0.2)
        return d * (1 + times[..., 0]) if self.moving and times is not None else d


class ShadedBlob(BlobField):
    """A blob at the origin whose colour changes across it (red with x, green with y)."""

    def __init__(self):
        super().__init__([0.0, 0.0, 0.0], 5.0, [0.0, 0.0, 1.0])

    def forward(self, positions, viewdirs, times=None) -> FieldOutput:
        colour = torch.stack([torch.sigmoid(4 * positions[..., 0]), torch.sigmoid(4 * positions[..., 1]),
                              torch.full_like(positions[..., 0], 0.5)], -1)
        return FieldOutput(self.density(positions, times), colour)


def _grads(model, loss: torch.Tensor, part) -> float:
    """The summed |gradient| ``loss`` gives the parameters of ``part`` (a sub-module of ``model``)."""
    model.zero_grad()
    loss.backward(retain_graph=True)
    return sum(float(p.grad.abs().sum()) for p in part.parameters() if p.grad is not None)


def _rays(n: int = 64, time: float = 0.3) -> RayBundle:
    g = torch.Generator().manual_seed(0)
    origins = torch.tensor([0.0, 0.0, -3.0]).expand(n, 3)
    directions = torch.nn.functional.normalize(torch.cat([0.3 * (torch.rand(n, 2, generator=g) - 0.5),
                                                          torch.ones(n, 1)], dim=-1), dim=-1)
    return RayBundle(origins, directions, directions, torch.full((n, 1), 1.0), torch.full((n, 1), 5.0),
                     torch.full((n, 1), time))


def _renderer(static: RadianceField, dynamic: RadianceField, loss: DecompositionLoss | None = None,
              shadow: bool = False, render_steps_per_cell: float | None = None) -> DecompositionRenderer:
    grid = OccupancyGrid(BOX, 16)  # never probed: every cell occupied
    return DecompositionRenderer(DecomposedField(static, dynamic, shadow), grid, loss or DecompositionLoss(),
                                 steps_per_cell=4.0, update_every=0, early_stop=0.0,
                                 render_steps_per_cell=render_steps_per_cell)


@pytest.mark.parametrize("render_steps_per_cell", [None, 7.0])
def test_compositing_matches_a_slow_reference_of_the_additive_formula(render_steps_per_cell):
    """C = sum_i T_i (alpha_s c_s + alpha_d c_d) + T_N bg with T from the summed density, ray by ray in a loop;
    the mask is sum_i T_i alpha_d, depth and opacity those of the total density; a render at its own step
    (``render_steps_per_cell``) composites with that step's alphas."""
    static = BlobField([0.0, 0.0, 0.2], 6.0, [0.9, 0.2, 0.1])
    dynamic = BlobField([0.1, 0.0, -0.3], 4.0, [0.1, 0.3, 0.8], moving=True)
    renderer = _renderer(static, dynamic, render_steps_per_cell=render_steps_per_cell)
    rays, background = _rays(), torch.tensor([1.0, 1.0, 0.0])
    with torch.no_grad():
        out = renderer(rays, randomized=False, background=background)
        ray_ids, t, _, _ = renderer.march(rays, randomized=False)
    delta = renderer.render_step_size
    assert delta == pytest.approx(renderer.step_size * 4.0 / (render_steps_per_cell or 4.0))
    for r in range(rays.shape[0]):
        ts = t[ray_ids == r].double()
        points = rays.origins[r].double() + ts[:, None] * rays.directions[r].double()
        sigma_s = static.density(points.float()).double()
        sigma_d = dynamic.density(points.float(), torch.full((len(ts), 1), 0.3)).double()
        colour, mask, transmittance, depth = torch.zeros(3, dtype=torch.float64), 0.0, 1.0, 0.0
        for i in range(len(ts)):
            a_s, a_d = 1 - math.exp(-sigma_s[i] * delta), 1 - math.exp(-sigma_d[i] * delta)
            colour += transmittance * (a_s * static.colour.double() + a_d * dynamic.colour.double())
            mask += transmittance * a_d
            depth += transmittance * (1 - math.exp(-(sigma_s[i] + sigma_d[i]) * delta)) * float(ts[i])
            transmittance *= math.exp(-(sigma_s[i] + sigma_d[i]) * delta)
        colour += transmittance * background.double()
        assert torch.allclose(out.rgb[r].double(), colour, atol=1e-5)
        assert out.layers["mask"][r, 0] == pytest.approx(mask, abs=1e-5)
        assert out.opacity[r, 0] == pytest.approx(1 - transmittance, abs=1e-5)
        assert out.depth[r, 0] == pytest.approx(depth, abs=1e-4)
    assert 0.05 < float(out.layers["mask"].mean()) < 0.95  # both fields are seen


@pytest.mark.parametrize("empty", ["static", "dynamic"])
def test_compositing_reduces_to_the_single_field_formula_when_one_density_is_zero(empty):
    """With one field empty the decomposition renders exactly what the other renders alone (the background
    included, which with the dynamic field alone is still composited over what it leaves)."""
    solid = BlobField([0.0, 0.0, 0.0], 5.0, [0.7, 0.6, 0.1], moving=empty == "static")  # a static field has no t
    nothing = BlobField([0.0, 0.0, 0.0], 0.0, [0.0, 1.0, 0.0])
    static, dynamic = (nothing, solid) if empty == "static" else (solid, nothing)
    renderer = _renderer(static, dynamic)
    alone = OccupancyRenderer(solid, renderer.grid, 4.0, update_every=0, early_stop=0.0)
    rays, background = _rays(), torch.tensor([0.2, 0.4, 1.0])
    with torch.no_grad():
        both, single = renderer(rays, False, background), alone(rays, False, background)
    for name in ("rgb", "depth", "opacity"):
        assert torch.allclose(getattr(both, name), getattr(single, name), atol=1e-6), name
    expected_mask = single.opacity if empty == "static" else torch.zeros_like(single.opacity)
    assert torch.allclose(both.layers["mask"], expected_mask, atol=1e-6)


def test_the_background_belongs_to_the_static_layer():
    """A ray that misses every density sees the background: in the full render and in the static layer, never
    in the dynamic layer's mask; the static layer alone is the static field composited over the background."""
    static = BlobField([0.0, 0.0, 0.0], 5.0, [1.0, 0.0, 0.0])
    dynamic = BlobField([0.0, 0.0, 0.0], 5.0, [0.0, 0.0, 1.0], moving=True)
    renderer = _renderer(static, dynamic)
    rays = _rays()
    up = torch.tensor([[0.0, 0.0, 1.0]])
    miss = RayBundle(torch.tensor([[5.0, 5.0, -3.0]]), up, up, torch.ones(1, 1), torch.full((1, 1), 5.0),
                     torch.full((1, 1), 0.3))
    background = torch.tensor([0.0, 1.0, 0.0])
    with torch.no_grad():
        out = renderer(miss, False, background)
        assert torch.allclose(out.rgb, background[None]) and float(out.layers["mask"]) == 0
        static_layer = layer_renderer(renderer, "static")(rays, False, background)
        plain = OccupancyRenderer(static, renderer.grid, 4.0, update_every=0, early_stop=0.0)(rays, False, background)
    assert torch.allclose(static_layer.rgb, plain.rgb, atol=1e-4)


def test_skewed_binary_entropy_at_known_shares():
    shares = torch.tensor([0.0, 0.5, 1.0])
    plain = skewed_binary_entropy(shares, 1.0)
    assert plain[0] < 1e-4 and plain[2] < 1e-4 and plain[1] == pytest.approx(math.log(2), abs=1e-6)
    skewed = skewed_binary_entropy(torch.tensor([0.5, 2 ** -0.5]), 2.0)  # H(0.25) and the peak H(0.5)
    assert skewed[0] == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75)), abs=1e-6)
    assert skewed[1] == pytest.approx(math.log(2), abs=1e-6)
    share = torch.tensor([0.3], requires_grad=True)  # the gradient at 0 and 1 is finite
    skewed_binary_entropy(torch.cat([share, torch.zeros(1), torch.ones(1)]), 2.0).sum().backward()
    assert torch.isfinite(share.grad).all()


def test_skewed_entropy_has_a_finite_gradient_at_zero_below_a_skew_of_one():
    """With k < 1 the power w^k has an infinite slope at 0; the entropy clamps the share first, so a pixel no
    field covers gives no gradient, not a NaN (a mask_entropy_skew of 0.5 made training NaN at its second step)."""
    share = torch.tensor([0.0, 1e-3, 0.25, 0.9, 1.0], requires_grad=True)
    value = skewed_binary_entropy(share, 0.5)
    assert float(value[2].detach()) == pytest.approx(math.log(2), rel=1e-6)  # its peak at w = 2^(-1/k) = 1/4
    value.sum().backward()
    assert bool(torch.isfinite(share.grad).all()) and float(share.grad[0]) == 0.0
    with pytest.raises(InputError, match="mask_entropy_skew must be positive"):
        DecompositionLoss(mask_entropy_skew=0.0)
    with pytest.raises(InputError, match="entropy_skew must be positive"):
        DecompositionLoss(entropy_skew=-1.0)


def test_entropy_weight_ramps_exponentially():
    assert ramped(1e-3, 1e-2, 0.0) == pytest.approx(1e-5)
    assert ramped(1e-3, 1e-2, 0.5) == pytest.approx(1e-4)
    assert ramped(1e-3, 1e-2, 1.0) == pytest.approx(1e-3)
    assert ramped(1e-3, 1.0, 0.3) == pytest.approx(1e-3)


def test_trim_quantile_rises_linearly_to_its_final_value_or_stays():
    rising = DecompositionLoss(robust_static=0.9, robust_final=0.98)
    assert [trim_quantile(rising, p) for p in (0.0, 0.5, 1.0, 2.0)] == pytest.approx([0.9, 0.94, 0.98, 0.98])
    assert trim_quantile(DecompositionLoss(robust_static=0.9), 0.7) == 0.9  # robust_final 0: constant


def test_saturated_area_is_the_mean_for_a_haze_and_saturates_for_a_covered_pixel():
    masks = torch.tensor([[0.0], [0.5], [1.0]], requires_grad=True)
    assert float(saturated_area(masks.detach(), None)) == pytest.approx(0.5)
    s = 0.3
    expected = s * (math.log1p(0.5 / s) + math.log1p(1.0 / s)) / 3
    value = saturated_area(masks, s)
    assert float(value.detach()) == pytest.approx(expected, rel=1e-6)
    (grad,) = torch.autograd.grad(value, masks)
    # the mean's gradient (1/3 each) at m = 0, s / (s + m) of it elsewhere: a covered pixel pays 1 + 1/s times less
    assert grad[:, 0].tolist() == pytest.approx([1 / 3, s / (s + 0.5) / 3, s / (s + 1.0) / 3], rel=1e-5)
    tiny = torch.full((4, 1), 1e-4)
    assert float(saturated_area(tiny, s)) == pytest.approx(float(tiny.mean()), rel=1e-3)  # a faint haze: the mean
    with pytest.raises(ValueError, match="positive"):
        saturated_area(masks, 0.0)
    with pytest.raises(InputError, match="dynamic_area_saturation must be positive"):
        DecompositionLoss(dynamic_area_saturation=-1.0)


def test_patch_colour_smoothness_compares_each_pixels_own_colour_with_its_neighbours():
    """One 2x2 patch, row by row: an edge pixel (mask 0.4) whose own colour is 0.1 below its neighbours' (mask 1,
    own colour 0.5 in every channel), which agree. Of the four pairs, the two with the edge pixel count
    0.4 * 3 * 0.1^2 each; the value is their mean over the four. Its gradient raises the edge pixel's own colour:
    at a fixed premultiplied colour, it lowers the mask there (the own colour is their ratio)."""
    mask = torch.tensor([[1.0], [0.4], [1.0], [1.0]], requires_grad=True)
    own = torch.tensor([0.5, 0.4, 0.5, 0.5])[:, None].repeat(1, 3)
    colour = (own * mask).detach().requires_grad_()
    value = patch_colour_smoothness(colour, mask, 2)
    assert float(value.detach()) == pytest.approx(2 * 0.4 * 3 * 0.1 ** 2 / 4, rel=1e-5)
    value.backward()
    assert (colour.grad[1] < 0).all()  # descent raises the edge pixel's premultiplied colour ...
    assert float(mask.grad[1]) > 0  # ... and at the same colour a smaller mask raises its own colour
    # a pixel the dynamic layer does not cover carries no weight, however its colour differs
    empty = torch.tensor([[1.0], [0.0], [1.0], [1.0]])
    assert float(patch_colour_smoothness(own * empty, empty, 2)) == pytest.approx(0.0, abs=1e-7)
    with pytest.raises(ValueError, match="whole 2x2 patches"):
        patch_colour_smoothness(colour[:3], mask[:3], 2)
    with pytest.raises(ValueError, match="within ray patches"):
        patch_colour_smoothness(colour, mask, 1)
    with pytest.raises(InputError, match="robust_patch >= 2"):
        DecompositionLoss(dynamic_colour_smoothness=0.1, robust_static=0.9, robust_patch=1)
    with pytest.raises(InputError, match="0 \\(off\\) or positive"):
        DecompositionLoss(dynamic_colour_smoothness=-1.0)


def test_colour_jitter_is_the_expected_colour_change_a_cell_away_weighted_by_the_dynamic_layer():
    """A dynamic colour linear in x, ``0.5 + g x`` in each channel: a jitter ``e`` changes it by ``g e_x``, so the
    term's expectation is ``3 g^2 s^2`` times each ray's dynamic weight summed (its mask), ``s`` the jitter's
    spread (here the renderer grid's cell, 2 / 16: a blob has no levels); a Monte Carlo estimate over the
    batch's samples. Off, the renderer hands no such term over; negative, the loss is refused."""

    class LinearColourBlob(BlobField):
        def forward(self, positions, viewdirs, times=None) -> FieldOutput:
            colour = (0.5 + 0.5 * positions[..., :1]).expand(*positions.shape[:-1], 3)
            return FieldOutput(self.density(positions, times), colour)

    loss = DecompositionLoss(entropy_ramp=1.0, dynamic_colour_jitter=2.0)
    renderer = _renderer(BlobField([0.0, 0.0, 0.0], 1.0, [1.0, 0.0, 0.0]),
                         LinearColourBlob([0.0, 0.0, 0.0], 5.0, [0.0, 0.0, 1.0]), loss)
    assert renderer.jitter_scale() == pytest.approx(2.0 / 16)
    torch.manual_seed(0)
    out = renderer(_rays(256), randomized=False, background=torch.ones(3))
    expected = 3 * 0.5 ** 2 * (2.0 / 16) ** 2 * float(out.layers["mask"].mean())
    assert float(out.terms["dynamic_colour_jitter"]) == pytest.approx(expected, rel=0.15)
    losses = renderer.losses(out, torch.zeros(256, 3))
    assert float(losses["dynamic_colour_jitter"]) == pytest.approx(2.0 * float(out.terms["dynamic_colour_jitter"]))
    renderer.decomposition = replace(loss, dynamic_colour_jitter=0.0)
    assert "dynamic_colour_jitter" not in renderer(_rays(16), randomized=False, background=torch.ones(3)).terms
    with pytest.raises(InputError, match="dynamic_colour_jitter must be 0"):
        DecompositionLoss(dynamic_colour_jitter=-0.5)


def test_own_colour_error_prefers_the_opaque_object_to_a_faint_darker_layer_over_the_background():
    """Two fits of one pixel (colour ``t = (0.6, 0.7, 0.8)``) over a white background: the object opaque in its
    own colour (``m = 1``, ``C_d = t``), and a layer half as opaque and darker (``m = 1/2``, ``C_d = t - 1/2``,
    own colour ``2 t - 1``) with the white showing through the rest. Both render ``t``; the term is 0 for the
    first and ``|C_d - t / 2|^2`` for the second. Its gradient moves the premultiplied colour towards ``m t`` and
    never the mask (held fixed); a layer that covers nothing pays nothing."""
    target = torch.tensor([[0.6, 0.7, 0.8]])
    opaque = own_colour_error(target.clone(), torch.ones(1, 1), target)
    assert float(opaque) == pytest.approx(0.0, abs=1e-12)
    colour = (target - 0.5).requires_grad_(True)  # + (1 - 1/2) * white = target: the same render
    mask = torch.full((1, 1), 0.5, requires_grad=True)
    faint = own_colour_error(colour, mask, target)
    assert float(faint.detach()) == pytest.approx(float(((target - 0.5) - 0.5 * target).square().sum()), rel=1e-6)
    faint.backward()
    assert (colour.grad < 0).all()  # towards m t = (0.3, 0.35, 0.4) from (0.1, 0.2, 0.3)
    assert mask.grad is None
    assert float(own_colour_error(torch.zeros(1, 3), torch.zeros(1, 1), target)) == 0.0
    # with a power p the error is weighted by m^p more: (1/2)^2 of it here
    assert float(own_colour_error(colour, mask, target, power=2.0).detach()) == pytest.approx(0.25 * float(faint.detach()))
    with pytest.raises(InputError, match="dynamic_own_colour_power must be 0 or positive"):
        DecompositionLoss(dynamic_own_colour_power=-1.0)
    with pytest.raises(InputError, match="dynamic_own_colour must be 0"):
        DecompositionLoss(dynamic_own_colour=-1.0)


def test_the_renderer_scores_the_dynamic_layers_own_colour_against_the_pixels_when_asked():
    """With ``dynamic_own_colour`` the training render carries the dynamic layer's premultiplied colour, and the
    loss is the weight times :func:`own_colour_error` of it, the mask and the target; its gradient reaches the
    dynamic colour and not the dynamic density (the weights are held fixed). Off, neither is there."""

    class LearntBlob(BlobField):
        def __init__(self):
            super().__init__([0.0, 0.0, 0.0], 5.0, [0.0, 0.0, 1.0])
            self.scale, self.colour = torch.nn.Parameter(torch.tensor(5.0)), torch.nn.Parameter(self.colour)

    loss = DecompositionLoss(entropy_ramp=1.0, dynamic_own_colour=0.5)
    dynamic = LearntBlob()
    renderer = _renderer(BlobField([0.0, 0.0, 0.0], 1.0, [1.0, 0.0, 0.0]), dynamic, loss)
    out = renderer(_rays(32), randomized=False, background=torch.ones(3))
    target = torch.rand(32, 3, generator=torch.Generator().manual_seed(1))
    colour, mask = out.layers["dynamic_premultiplied"], out.layers["mask"]
    assert float(mask.max()) > 0.5
    assert torch.allclose(colour.detach(), mask.detach() * torch.tensor([0.0, 0.0, 1.0]), atol=1e-5)
    losses = renderer.losses(out, target)
    expected = 0.5 * float(own_colour_error(colour, mask, target).detach())
    assert float(losses["dynamic_own_colour"].detach()) == pytest.approx(expected)
    losses["dynamic_own_colour"].backward()
    assert float(dynamic.colour.grad.abs().sum()) > 0 and dynamic.scale.grad is None
    renderer.decomposition = replace(loss, dynamic_own_colour=0.0)
    off = renderer(_rays(32), randomized=False, background=torch.ones(3))
    assert "dynamic_premultiplied" not in off.layers and "dynamic_own_colour" not in renderer.losses(off, target)
    with torch.no_grad():  # an evaluation render carries no training layers
        renderer.decomposition = loss
        assert "dynamic_premultiplied" not in renderer(_rays(8), randomized=False).layers


def test_occluding_share_is_what_the_static_render_leaves_behind_the_dynamic_layer():
    """Two rays of three samples: the static weights (0.1, 0.6, 0.2) with only the last beyond the dynamic layer
    (a correction at a static surface: 1 - 0.7), and (0.0, 0.1, 0.5) with the last two beyond it (what is behind
    is far: 1 - 0, the background's 0.4 included)."""
    weights = torch.tensor([0.1, 0.6, 0.2, 0.0, 0.1, 0.5])
    behind = torch.tensor([False, False, True, False, True, True])
    ray_ids = torch.tensor([0, 0, 0, 1, 1, 1])
    share = occluding_share(weights, behind, ray_ids, 2)
    assert torch.allclose(share, torch.tensor([[0.3], [1.0]]))
    with pytest.raises(InputError, match="dynamic_own_colour_margin must be 0"):
        DecompositionLoss(dynamic_own_colour_margin=-1.0)


@pytest.mark.parametrize("static_z, occluding", [(0.7, True), (-0.5, False)])
def test_the_own_colour_is_asked_of_a_dynamic_layer_in_front_of_the_static_one_only(static_z, occluding):
    """With a margin, each ray's own colour error is weighted by its occluding share: a dynamic blob at z = -0.5
    (the rays come from z = -3) in front of a static blob at z = 0.7 occludes it (share near 1); at the static
    blob's own place it is a correction of it (share near 0: the static blob's opacity lies within the margin of
    2 cells but for its tail). The loss is the weighted error."""
    loss = DecompositionLoss(entropy_ramp=1.0, dynamic_own_colour=1.0, dynamic_own_colour_margin=2.0)
    renderer = _renderer(BlobField([0.0, 0.0, static_z], 8.0, [1.0, 0.0, 0.0]),
                         BlobField([0.0, 0.0, -0.5], 2.0, [0.0, 0.0, 1.0]), loss)
    out = renderer(_rays(16), randomized=False, background=torch.ones(3))
    share = out.layers["dynamic_occludes"]
    if occluding:
        assert float(share.min()) > 0.95
    else:
        assert float(share.max()) < 0.4 and float(share.mean()) < 0.2  # the blob's tail beyond the margin
    target = torch.full((16, 3), 0.5)
    colour, mask = out.layers["dynamic_premultiplied"], out.layers["mask"]
    expected = float(own_colour_error(colour, mask, target, weight=share).detach())
    assert float(renderer.losses(out, target)["dynamic_own_colour"].detach()) == pytest.approx(expected)


class LateBlob(BlobField):
    """A blob that is there only over the clip's second half (density 0 at t <= 1/2)."""

    def density(self, positions, times=None):
        return super().density(positions) * (times[..., 0] > 0.5).to(positions)


@pytest.mark.parametrize("dynamic, time, share", [(BlobField([0.0, 0.0, 0.0], 0.5, [0.0, 0.0, 1.0]), 0.9, 1.0),
                                                  (LateBlob([0.0, 0.0, 0.0], 0.5, [0.0, 0.0, 1.0]), 0.9, 0.5)])
def test_persistence_is_the_dynamic_opacity_that_is_there_at_another_random_time(dynamic, time, share):
    """The persistence term sums, along each ray, the opacity of the smaller of the dynamic densities at the ray's
    time and at a random other time (uniform over the clip, one per sample). A blob the same at every time pays
    its whole optical depth, ``sum_i alpha_i``, which for a faint blob is ``-log(1 - mask)`` to within a percent
    (each ``sigma delta`` below 0.02); a blob there only over the second half, seen at t = 0.9, pays about half of
    it (a random time falls in the first half half the time)."""
    loss = DecompositionLoss(entropy_ramp=1.0, persistence=1.0)
    field = DecomposedField(BlobField([0.0, 0.0, 0.0], 0.0, [1.0, 0.0, 0.0]), dynamic, persistence=True)
    renderer = DecompositionRenderer(field, OccupancyGrid(BOX, 16), loss, steps_per_cell=4.0, update_every=0,
                                     early_stop=0.0)
    torch.manual_seed(0)
    out = renderer(_rays(256, time=time), randomized=False, background=torch.ones(3))
    depth = float(-torch.log1p(-out.layers["mask"].clamp(max=1 - 1e-6)).mean())
    assert depth > 0.1  # the rays cross the blob
    assert float(out.terms["persistence"]) == pytest.approx(share * depth, rel=0.01 if share == 1.0 else 0.1)
    assert float(renderer.losses(out, torch.zeros(256, 3))["persistence"]) == pytest.approx(
        float(out.terms["persistence"]))


def test_training_terms_and_their_weights():
    """Each term at a known value: with equal densities the share is 1/2 everywhere, so the visibility-weighted
    entropy is H(2^-k) times the mean opacity; the area term is the mean mask, the mask entropy H(mask^k)."""
    static, dynamic = BlobField([0.0, 0.0, 0.0], 5.0, [1.0, 0.0, 0.0]), BlobField([0.0, 0.0, 0.0], 5.0, [0.0, 0.0, 1.0])
    loss = DecompositionLoss(entropy=2.0, entropy_skew=2.0, entropy_ramp=1.0, dynamic_area=3.0, shadow=0.0)
    renderer = _renderer(static, dynamic, loss)
    rays = _rays()
    out = renderer(rays, randomized=False, background=torch.ones(3))
    h = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))  # H(w^2) at w = 1/2
    # each sample's entropy weighted by what it adds to its pixel: H times the mean opacity
    assert float(out.terms["entropy"]) == pytest.approx(h * float(out.opacity.mean()), abs=1e-5)
    assert float(out.terms["dynamic_area"]) == pytest.approx(float(out.layers["mask"].mean()), abs=1e-6)
    expected_mask_entropy = skewed_binary_entropy(out.layers["mask"].detach(), 2.0).mean()
    assert float(out.terms["mask_entropy"].detach()) == pytest.approx(float(expected_mask_entropy), abs=1e-6)
    losses = renderer.losses(out, torch.zeros(rays.shape[0], 3))
    assert float(losses["entropy"]) == pytest.approx(2.0 * float(out.terms["entropy"]))
    assert float(losses["dynamic_area"]) == pytest.approx(3.0 * float(out.terms["dynamic_area"]))
    assert "shadow" not in losses and "shadow" not in out.terms
    # with dynamic_area_until, the area term up to that fraction of training and none of it from there on
    renderer.decomposition = replace(loss, dynamic_area_until=0.5)
    renderer.progress = 0.4
    assert float(renderer.losses(out, torch.zeros(rays.shape[0], 3))["dynamic_area"]) == \
        pytest.approx(float(losses["dynamic_area"]))
    renderer.progress = 0.5
    assert "dynamic_area" not in renderer.losses(out, torch.zeros(rays.shape[0], 3))
    # the area's log form is the term the renderer hands over with dynamic_area_saturation
    renderer.decomposition = replace(loss, dynamic_area_saturation=0.3)
    saturated = renderer(rays, randomized=False, background=torch.ones(3))
    assert float(saturated.terms["dynamic_area"]) == \
        pytest.approx(float(saturated_area(saturated.layers["mask"].detach(), 0.3)), abs=1e-6)
    # the colour smoothness is the term the renderer hands over, of the dynamic layer over its patches, weighted in
    # the losses: with no static density the full render before the white background is the dynamic layer
    smooth_loss = replace(loss, dynamic_colour_smoothness=0.5, robust_static=0.9, robust_patch=2)
    smoothed_renderer = _renderer(BlobField([0.0, 0.0, 0.0], 0.0, [1.0, 0.0, 0.0]), ShadedBlob(), smooth_loss)
    smoothed_renderer.ray_patch = 2
    smoothed = smoothed_renderer(rays, randomized=False, background=torch.ones(3))
    dynamic_rgb = smoothed.rgb - (1.0 - smoothed.opacity)
    expected = patch_colour_smoothness(dynamic_rgb, smoothed.layers["mask"], 2)
    assert float(expected) > 1e-4  # the colour varies across the patches
    assert float(smoothed.terms["dynamic_colour_smoothness"]) == pytest.approx(float(expected), rel=1e-4)
    assert float(smoothed_renderer.losses(smoothed, torch.zeros(rays.shape[0], 3))["dynamic_colour_smoothness"]) \
        == pytest.approx(0.5 * float(smoothed.terms["dynamic_colour_smoothness"]), rel=1e-6)


def test_the_veil_is_the_static_opacity_in_front_of_what_the_dynamic_field_shows_and_moves_only_the_static_field():
    """Against a loop over each ray's samples, sum_i T_i alpha_s,i sum_{j>=i} T_j alpha_d,j, averaged over the
    rays; with the robust static field's detach its gradient still reaches the static field only, and nothing
    of it is left where the dynamic field is empty. The mask entropy takes its own skew when given one."""
    torch.manual_seed(0)
    model = build_model(ModelConfig("decomp", overrides={"robust_static": 0.9, "veil_weight": 2.0,
                                                         "mask_entropy_skew": 1.0}), BOX)
    assert model.decomposition.veil == 2.0 and model.decomposition.mask_entropy_skew == 1.0
    renderer = DecompositionRenderer(model.field, OccupancyGrid(BOX, 16), model.decomposition, 4.0,
                                     update_every=0, early_stop=0.0)
    rays = _rays()
    out = renderer(rays, randomized=False, background=torch.ones(3))
    with torch.no_grad():
        ray_ids, t, _, _ = renderer.march(rays, randomized=False)
        delta, expected = renderer.step_size, []
        for r in range(rays.shape[0]):
            points = rays.origins[r] + t[ray_ids == r][:, None] * rays.directions[r]
            field = model.field(points, rays.viewdirs[r].expand_as(points), rays.times[r].expand(len(points), 1))
            sigma_s, sigma_d = (field.extras[k].double() for k in ("static_density", "dynamic_density"))
            a_s, a_d = 1 - torch.exp(-sigma_s * delta), 1 - torch.exp(-sigma_d * delta)
            transmittance = torch.exp(-torch.cumsum((sigma_s + sigma_d) * delta, 0) + (sigma_s + sigma_d) * delta)
            shown = transmittance * a_d
            expected.append(float((transmittance * a_s * shown.flip(0).cumsum(0).flip(0)).sum()))
    assert float(out.terms["veil"].detach()) == pytest.approx(float(np.mean(expected)), rel=1e-4, abs=1e-7)
    assert float(out.terms["veil"].detach()) > 0
    expected_mask_entropy = skewed_binary_entropy(out.layers["mask"].detach(), 1.0).mean()
    assert float(out.terms["mask_entropy"].detach()) == pytest.approx(float(expected_mask_entropy), abs=1e-6)
    losses = renderer.losses(out, torch.zeros(rays.shape[0], 3))
    assert float(losses["veil"]) == pytest.approx(2.0 * float(out.terms["veil"]))
    assert _grads(model, losses["veil"], model.field.static) > 0
    assert _grads(model, losses["veil"], model.field.dynamic) == 0
    # with veil_from, nothing of it before that fraction of training, all of it from there on
    renderer.decomposition = replace(renderer.decomposition, veil_from=0.5)
    renderer.progress = 0.4
    assert "veil" not in renderer.losses(out, torch.zeros(rays.shape[0], 3))
    renderer.progress = 0.5
    assert float(renderer.losses(out, torch.zeros(rays.shape[0], 3))["veil"]) == pytest.approx(float(losses["veil"]))
    # no dynamic density, nothing for a static haze to veil
    static = BlobField([0.0, 0.0, 0.2], 6.0, [0.9, 0.2, 0.1])
    alone = _renderer(static, BlobField([0.0, 0.0, 0.0], 0.0, [0.0, 0.0, 1.0]), DecompositionLoss(veil=1.0))
    assert float(alone(rays, randomized=False, background=torch.ones(3)).terms["veil"]) == 0.0


def test_shadow_darkens_only_the_static_colour_and_is_penalised():
    torch.manual_seed(0)
    model = build_model(ModelConfig("decomp", "shadow"), BOX)
    field = model.field
    assert field.shadow and field.dynamic.config.aux_outputs == 1
    points, dirs = torch.rand(50, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    times = torch.full((50, 1), 0.4)
    out = field(points, dirs, times)
    rho = out.extras["shadow"]
    assert torch.allclose(out.extras["static_rgb"], field.static(points, dirs).rgb * (1 - rho[:, None]), atol=1e-6)
    assert torch.allclose(out.extras["dynamic_rgb"], field.dynamic(points, dirs, times).rgb, atol=1e-6)
    assert torch.allclose(out.density, field.static.density(points) + field.dynamic.density(points, times), atol=1e-5)
    # the penalty, for a shadow field that outputs a constant rho = sigmoid(b)
    model.field.dynamic.color_mlp.output.weight.data[3] = 0
    model.field.dynamic.color_mlp.output.bias.data[3] = 0.0  # rho = 1/2
    grid_free = DecompositionRenderer(model.field, OccupancyGrid(BOX, 16), model.decomposition, 4.0,
                                      update_every=0, early_stop=0.0)
    with torch.no_grad():
        static_weight = layer_renderer(grid_free, "static")(_rays(), False, torch.ones(3)).opacity
    with torch.enable_grad():
        result = grid_free(_rays(), randomized=False, background=torch.ones(3))
    assert float(result.terms["shadow"].detach()) > 0
    assert float(result.terms["shadow"].detach()) <= 0.25 * float(static_weight.mean()) + 1e-6


def test_trimmed_mse_ignores_the_rays_beyond_its_quantile():
    """Per-ray errors 0, 1, 4 and 100 (a channel's squared error, the same in all three): the median is 2.5, so
    the 0.5 quantile keeps the first two rays (MSE 0.5) and the outliers get no gradient."""
    target = torch.zeros(4, 3)
    prediction = torch.tensor([0.0, 1.0, 2.0, 10.0])[:, None].repeat(1, 3).requires_grad_()
    loss = trimmed_mse(prediction, target, 0.5)
    assert float(loss.detach()) == pytest.approx(0.5)
    loss.backward()
    assert (prediction.grad[2:] == 0).all() and (prediction.grad[1] != 0).all()
    assert float(trimmed_mse(prediction.detach(), target, 1.0)) == pytest.approx((0 + 1 + 4 + 100) / 4)


def test_masked_mse_weights_each_ray_by_what_the_dynamic_layer_leaves_uncovered():
    """Errors 1 and 9 (per channel), masks 0 and 0.75: weights 1 and 0.25, so (1 * 1 + 0.25 * 9) / 1.25 = 2.6;
    a fully covered ray teaches nothing."""
    prediction, target = torch.tensor([[1.0] * 3, [3.0] * 3]).requires_grad_(), torch.zeros(2, 3)
    loss = masked_mse(prediction, target, torch.tensor([[0.0], [0.75]]))
    assert float(loss.detach()) == pytest.approx(2.6)
    covered = masked_mse(prediction, target, torch.tensor([[0.0], [1.0]]))
    covered.backward()
    assert float(covered.detach()) == pytest.approx(1.0) and (prediction.grad[1] == 0).all()


def test_trimmed_mse_over_patches_trims_a_crowd_of_outliers_and_keeps_scattered_ones():
    """Two 2x2 patches, all errors 0 but three big ones: in the first patch one outlier (a quarter of it, under
    the share of one half: kept), in the second two (a half: trimmed). Per ray, all three would be trimmed."""
    error = torch.tensor([0.0, 3.0, 0.0, 0.0, 5.0, 0.0, 4.0, 0.0])
    prediction, target = error.sqrt()[:, None].repeat(1, 3).requires_grad_(), torch.zeros(8, 3)
    loss = trimmed_mse(prediction, target, 0.5, patch=2, share=0.5)
    assert float(loss.detach()) == pytest.approx(3.0 / 6)
    loss.backward()
    assert (prediction.grad[[4, 6]] == 0).all() and (prediction.grad[1] != 0).all()
    assert float(trimmed_mse(prediction.detach(), target, 0.5)) == pytest.approx(0.0)  # per ray: all three out
    with pytest.raises(ValueError, match="whole 2x2 patches"):
        trimmed_mse(prediction[:6], target[:6], 0.5, patch=2)


def test_a_patched_robust_decomposition_trains_on_whole_patches(tmp_path, synthetic_video):
    """``robust_patch`` 3: every training batch is whole 3x3 squares of pixels, and training runs."""
    from pipeline.data.datasets import load_dataset
    from pipeline.train import TrainConfig, train
    from pipeline.train_loop import init_state, train_step

    config = TrainConfig(data=str(synthetic_video), model="decomp", steps=2, batch_rays=100,
                         model_overrides={"robust_patch": 3}).with_preset_defaults()
    dataset = load_dataset(synthetic_video)
    state = init_state(config, dataset, torch.device("cpu"))
    assert state.model.ray_patch == 3
    import pipeline.train_loop as loop

    seen = []
    original = loop.sample_batch

    def recording(*args, **kwargs):
        rays, colors = original(*args, **kwargs)
        seen.append(rays.shape[0])
        return rays, colors

    loop.sample_batch = recording
    try:
        train_step(state, config, dataset, torch.device("cpu"))
    finally:
        loop.sample_batch = original
    assert seen[0] % 9 == 0 and seen[0] > 0
    summary = train(TrainConfig(data=str(synthetic_video), model="decomp", steps=3,
                                model_overrides={"robust_patch": 3}), tmp_path / "run", show_progress=False)
    assert summary["step"] == 3


def test_robust_static_trains_each_field_from_its_own_render():
    """With ``robust_static`` the full render (the same colour as without it) trains the dynamic field only and
    the static field learns from its own render, which is the static layer composited over the background."""
    torch.manual_seed(0)
    model = build_model(ModelConfig("decomp", overrides={"robust_static": 0.9}), BOX)
    renderer = DecompositionRenderer(model.field, OccupancyGrid(BOX, 16), model.decomposition, 4.0,
                                     update_every=0, early_stop=0.0)
    plain = DecompositionRenderer(model.field, renderer.grid, DecompositionLoss(), 4.0, update_every=0, early_stop=0.0)
    rays, background = _rays(), torch.tensor([0.2, 0.5, 0.9])
    with torch.no_grad():
        static_layer = layer_renderer(renderer, "static")(rays, False, background)
        reference = plain(rays, False, background)
    out = renderer(rays, randomized=False, background=background)
    assert torch.allclose(out.rgb, reference.rgb, atol=1e-5)
    assert torch.allclose(out.layers["static_alone_rgb"], static_layer.rgb, atol=1e-5)
    losses = renderer.losses(out, torch.rand(rays.shape[0], 3, generator=torch.Generator().manual_seed(1)))

    assert _grads(model, losses["rgb"], model.field.static) == 0
    assert _grads(model, losses["rgb"], model.field.dynamic) > 0
    assert _grads(model, losses["static_robust"], model.field.dynamic) == 0
    assert _grads(model, losses["static_robust"], model.field.static) > 0
    for name in ("entropy", "mask_entropy", "dynamic_area"):
        assert _grads(model, losses[name], model.field.static) == 0, name
    # past robust_until both fields learn from the full render again, and the static field's own loss is gone
    late = DecompositionRenderer(model.field, renderer.grid, DecompositionLoss(robust_static=0.9, robust_until=0.5),
                                 4.0, update_every=0, early_stop=0.0)
    late.before_step(100, progress=0.6)
    late_losses = late.losses(late(rays, False, background), torch.rand(rays.shape[0], 3))
    assert "static_robust" not in late_losses and _grads(model, late_losses["rgb"], model.field.static) > 0


def test_weighted_training_samples_include_those_the_static_fields_own_render_weighs():
    """With ``train_min_weight`` the pass with gradients sees the samples whose full-render weight exceeds it,
    and while the static field learns from its own render also those whose weight in that render does: behind a
    dense dynamic blob the full render's weights are small where the static render's are not. Against a slow
    per-ray reference; past robust_until the rule is the full render's alone."""
    static = BlobField([0.0, 0.0, 0.5], 30.0, [1.0, 0.0, 0.0])
    dynamic = BlobField([0.0, 0.0, -0.5], 40.0, [0.0, 1.0, 0.0])
    loss = DecompositionLoss(robust_static=0.9, robust_until=0.5)
    renderer = DecompositionRenderer(DecomposedField(static, dynamic), OccupancyGrid(BOX, 16), loss, 4.0,
                                     update_every=0, early_stop=1e-4, train_min_weight=1e-4)
    rays = _rays(16)
    renderer.before_step(0, progress=0.0)
    renderer.field.static_apart = True
    ray_ids, t, sigma, features = renderer.march(rays, randomized=False,
                                                 keep=renderer._density_pass_features(rays))
    assert features is not None
    static_sigma = features.source[features.order][:, 0]
    positions = rays.origins[ray_ids] + t[:, None] * rays.directions[ray_ids]
    torch.testing.assert_close(static_sigma, static.density(positions))
    torch.testing.assert_close(sigma, static.density(positions) + dynamic.density(positions, rays.times[ray_ids]))
    weights, transmittance, _ = packed_weights(sigma, torch.full_like(t, renderer.step_size), ray_ids)
    keep = renderer._trained_samples(weights, transmittance, ray_ids, features)
    expected = torch.zeros_like(keep)
    for ray in ray_ids.unique():  # the reference: each ray's two renders, sample by sample
        rows = (ray_ids == ray).nonzero()[:, 0]
        full_t, alone_t = 1.0, 1.0
        for row in rows.tolist():
            alpha = 1 - math.exp(-float(sigma[row]) * renderer.step_size)
            alpha_alone = 1 - math.exp(-float(static_sigma[row]) * renderer.step_size)
            expected[row] = full_t * alpha > 1e-4 or alone_t * alpha_alone > 1e-4
            full_t, alone_t = full_t * (1 - alpha), alone_t * (1 - alpha_alone)
    assert torch.equal(keep, expected)
    assert int(keep.sum()) > int((weights > 1e-4).sum())  # the static blob behind the dynamic one
    renderer.field.static_apart = False  # past robust_until: the full render's weights alone
    assert renderer._density_pass_features(rays) is None
    assert torch.equal(renderer._trained_samples(weights, transmittance, ray_ids, None), weights > 1e-4)


def test_the_static_fields_own_loss_sees_only_the_uniform_rays():
    """With rays drawn by error (``uniform`` marks the others) the static field's trimmed loss is the loss of the
    uniform rays alone, while the full render's loss keeps every ray."""
    torch.manual_seed(0)
    model = build_model(ModelConfig("decomp", overrides={"robust_static": 0.9, "robust_final": 0.0}), BOX)
    renderer = DecompositionRenderer(model.field, OccupancyGrid(BOX, 16), model.decomposition, 4.0,
                                     update_every=0, early_stop=0.0)
    rays, background = _rays(), torch.tensor([0.2, 0.5, 0.9])
    target = torch.rand(rays.shape[0], 3, generator=torch.Generator().manual_seed(1))
    uniform = torch.arange(rays.shape[0]) % 3 > 0
    out = renderer(rays, randomized=False, background=background)
    leaning, plain = renderer.losses(out, target, uniform), renderer.losses(out, target)
    expected = trimmed_mse(out.layers["static_alone_rgb"][uniform], target[uniform], 0.9)
    torch.testing.assert_close(leaning["static_robust"], expected)
    assert not torch.allclose(plain["static_robust"], expected)
    torch.testing.assert_close(leaning["rgb"], plain["rgb"])


def test_a_deformed_dynamic_field_composes_one_canonical_object_and_its_motion():
    """``dynamic_deformation``: the dynamic field is fastdef's (a canonical plane field, no time planes, through a
    grid deformation); its regularisers reach the deformation's time planes; a shadow is refused with it."""
    from models.dynamic import DeformedField

    torch.manual_seed(0)
    deformation = dict(resolutions=(8, 16), channels=4, time_resolution=4, hidden=8)
    model = build_model(ModelConfig("decomp", overrides={"dynamic_deformation": deformation}), BOX)
    dynamic = model.field.dynamic
    assert isinstance(dynamic, DeformedField) and dynamic.canonical.time_planes is None
    points, times = torch.rand(30, 3) * 2 - 1, torch.full((30, 1), 0.4)
    with torch.no_grad():  # the deformation's output layer starts at zero: the canonical object, unmoved
        torch.testing.assert_close(dynamic.density(points, times), dynamic.canonical.density(points))
        dynamic.deformation.mlp.output.bias.copy_(torch.tensor([0.1, 0.0, 0.0]))
        shift = torch.tensor([0.1, 0.0, 0.0]) * (BOX[1] - BOX[0]) / 2
        torch.testing.assert_close(dynamic.density(points, times), dynamic.canonical.density(points + shift))
    assert "time_smoothness" in model.field.regularizers({"time_smoothness"})
    out = model(_rays(), randomized=False, background=torch.ones(3))
    assert out.layers["mask"].shape == (_rays().shape[0], 1)
    with pytest.raises(InputError, match="shadow"):
        build_model(ModelConfig("decomp", "shadow", overrides={"dynamic_deformation": deformation}), BOX)
    assert isinstance(build_model(ModelConfig("decomp", "deformed"), BOX).field.dynamic, DeformedField)


def test_a_track_is_piecewise_linear_through_its_knots_and_smooth_where_straight():
    """TrackDeformation: the path passes through each knot at its time, is linear between (and held beyond the
    clip's ends), every point moves by the same -p(t), and the smoothness is the knots' mean squared second
    difference (zero on a straight path at a constant speed)."""
    from models.dynamic import TrackDeformation

    track = TrackDeformation(3)
    with torch.no_grad():
        track.knots.copy_(torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0]]))
    times = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0, 1.5])
    expected = torch.tensor([[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 1, 0], [1, 2, 0], [1, 2, 0]], dtype=torch.float32)
    torch.testing.assert_close(track.position(times), expected)
    points = torch.rand(6, 3)
    torch.testing.assert_close(track(points, times[:, None]), -expected)
    torch.testing.assert_close(track(points[:1], torch.tensor([[0.25]])), -expected[1:2])
    # second difference (1, 2, 0) - 2 (1, 0, 0) + 0 = (-1, 2, 0): mean of its squares over the 3 coordinates
    torch.testing.assert_close(track.regularizers({"time_smoothness"})["time_smoothness"], torch.tensor(5 / 3))
    with torch.no_grad():
        track.knots.copy_(torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 0.0]]))
    assert track.regularizers({"time_smoothness"})["time_smoothness"] == 0
    assert track.regularizers({"tv"}) == {}
    with pytest.raises(InputError, match="at least 2 knots"):
        TrackDeformation(1)


def test_a_tracked_dynamic_field_is_one_object_moved_along_its_path():
    """``dynamic_track``: the dynamic field seen through a track: its density at time t is the unmoved field's at
    x - p(t) (so the object sits at its canonical place plus p(t)); the path's smoothness joins the regularisers
    and the path trains from the photometric loss; a shadow or a grid deformation beside it is refused."""
    from models.dynamic import DeformedField, TrackDeformation
    from models.presets import DECOMP_DYNAMIC

    torch.manual_seed(0)
    rigid = {"dynamic_track": 4, "dynamic": {**DECOMP_DYNAMIC, "resolutions": (8, 16), "time_resolution": None}}
    model = build_model(ModelConfig("decomp", overrides=rigid), BOX)
    dynamic = model.field.dynamic
    assert isinstance(dynamic, DeformedField) and isinstance(dynamic.deformation, TrackDeformation)
    assert dynamic.canonical.time_planes is None
    points = torch.rand(30, 3) - 0.5
    with torch.no_grad():
        torch.testing.assert_close(dynamic.density(points, torch.full((30, 1), 0.7)), dynamic.canonical.density(points))
        dynamic.deformation.knots[2:] = torch.tensor([0.2, -0.1, 0.05])  # t = 2/3 and later: moved by that
        torch.testing.assert_close(dynamic.density(points, torch.full((30, 1), 0.8)),
                                   dynamic.canonical.density(points - torch.tensor([0.2, -0.1, 0.05])))
    assert "time_smoothness" in model.field.regularizers({"time_smoothness"})
    out = model(_rays(), randomized=True, background=torch.ones(3))
    losses = model.losses(out, torch.rand(_rays().shape[0], 3, generator=torch.Generator().manual_seed(1)))
    sum(losses.values()).backward()
    assert dynamic.deformation.knots.grad.abs().sum() > 0
    with_planes = build_model(ModelConfig("decomp", overrides={"dynamic_track": 4}), BOX).field.dynamic
    assert with_planes.canonical.time_planes is not None  # the residual: what the path does not explain
    with pytest.raises(InputError, match="shadow"):
        build_model(ModelConfig("decomp", "shadow", overrides={"dynamic_track": 4}), BOX)
    with pytest.raises(InputError, match="not both"):
        build_model(ModelConfig("decomp", overrides={"dynamic_track": 4, "dynamic_deformation": {
            "resolutions": (8,), "channels": 2, "time_resolution": 2, "hidden": 4}}), BOX)


class CountingBlob(BlobField):
    """A :class:`BlobField` that counts the points it is looked up at."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.looked_up = 0

    def density(self, positions, times=None):
        self.looked_up += positions.reshape(-1, 3).shape[0]
        return super().density(positions, times)


def test_a_dynamic_occupancy_grid_looks_the_dynamic_field_up_only_where_it_holds_something():
    """With its own grid (probed with its density alone) the dynamic field is looked up only in that grid's
    occupied cells, around its blob, and counts as empty elsewhere: there the field is the static one; inside
    it is both fields' sum as without the grid; ``density`` agrees with ``forward``."""
    static, dynamic = BlobField((0.0, 0.0, 0.5), 2.0, (0.2, 0.4, 0.6)), CountingBlob((0.5, 0.5, -0.5), 8.0, (1., 0., 0.))
    grid = OccupancyGrid(BOX, 8, dilate=True)
    field = DecomposedField(static, dynamic, dynamic_grid=grid)
    grid.update(dynamic.density, step_size=0.05)
    points = torch.rand(4000, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    dirs, times = torch.nn.functional.normalize(torch.ones(4000, 3), dim=-1), torch.full((4000, 1), 0.4)
    inside = grid.query(points)
    assert 0.02 < inside.float().mean() < 0.6  # the blob's cells and their neighbours, not the whole box
    dynamic.looked_up = 0
    out = field(points, dirs, times)
    assert dynamic.looked_up == int(inside.sum())
    expected = static.density(points) + torch.where(inside, dynamic.density(points, times), 0.0)
    torch.testing.assert_close(out.density, expected)
    torch.testing.assert_close(field.density(points, times), expected)
    torch.testing.assert_close(out.rgb[~inside], static.colour.expand(int((~inside).sum()), 3))
    assert torch.all(out.extras["dynamic_density"][~inside] == 0)
    # what the grid leaves out is little: the blob's density there is below a step's opacity threshold
    outside_alpha = 1 - torch.exp(-dynamic.density(points[~inside], times[~inside]) * 0.05)
    assert float(outside_alpha.max()) < 0.01
    field.dynamic_sparse = False  # looked up everywhere again
    full = static.density(points) + dynamic.density(points, times)
    torch.testing.assert_close(field(points, dirs, times).density, full)


def test_the_persistence_term_looks_the_dynamic_field_up_again_only_inside_its_grid_and_is_the_same():
    """With the dynamic grid in use, the second lookup at a random time is made only where the dynamic field was
    looked up at the sample's own time; elsewhere its density is 0 at that time, so the term's min is 0 either
    way: the term equals the one with the second lookup everywhere (the same random times), at fewer lookups."""
    static, dynamic = BlobField((0.0, 0.0, 0.5), 2.0, (0.2, 0.4, 0.6)), CountingBlob((0.5, 0.5, -0.5), 8.0, (1., 0., 0.))
    grid = OccupancyGrid(BOX, 8, dilate=True)
    field = DecomposedField(static, dynamic, persistence=True, dynamic_grid=grid)
    grid.update(dynamic.density, step_size=0.05)
    points = torch.rand(4000, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    dirs, times = torch.nn.functional.normalize(torch.ones(4000, 3), dim=-1), torch.full((4000, 1), 0.4)
    inside = grid.query(points)
    torch.manual_seed(1)
    dynamic.looked_up = 0
    sparse = field(points, dirs, times).extras
    assert dynamic.looked_up == 2 * int(inside.sum())  # at the sample's time and at another, inside only
    torch.manual_seed(1)
    other = torch.rand_like(times)  # the random times the lookup drew
    everywhere = dynamic.density(points, other)
    term = torch.minimum(sparse["dynamic_density"], sparse["dynamic_density_elsewhen"])
    torch.testing.assert_close(term, torch.minimum(sparse["dynamic_density"], everywhere))
    assert torch.all(sparse["dynamic_density_elsewhen"][~inside] == 0)


def test_the_dynamic_grid_is_probed_with_the_dynamic_field_and_used_from_its_start_fraction():
    """``dynamic_occupancy``: a grid at half the renderer's resolution; each refresh probes it with the dynamic
    density; the dynamic field is looked up sparsely only from ``dynamic_sparse_from`` on; the shadow, which
    darkens the static field anywhere, is refused beside it (its preset has no dynamic grid)."""
    torch.manual_seed(0)
    model = build_model(ModelConfig("decomp", overrides={"dynamic_occupancy": True, "dynamic_sparse_from": 0.5,
                                                          "grid_resolution": 16}), BOX)
    grid = model.field.dynamic_grid
    assert grid.resolution == 8 and model.grid.resolution == 16 and bool((grid.density < 0).all())
    model.before_step(0, progress=0.2)
    assert bool((grid.density >= 0).all()) and not model.field.dynamic_sparse
    points = torch.rand(64, 3) * 2 - 1
    model.before_step(1, progress=0.5)
    assert model.field.dynamic_sparse
    with torch.no_grad():
        where = grid.query(points)
        expected = model.field.static.density(points) + \
            torch.where(where, model.field.dynamic.density(points, torch.full((64, 1), 0.3)), 0.0)
        torch.testing.assert_close(model.field.density(points, torch.full((64, 1), 0.3)), expected)
    binned = build_model(ModelConfig("decomp", overrides={"dynamic_time_bins": 4, "grid_resolution": 16}), BOX)
    grid, field = binned.field.dynamic_grid, binned.field
    assert grid.time_bins == 4
    grid.occupied = torch.zeros_like(grid.occupied)
    grid.occupied[2] = True  # the dynamic field only at times in [0.5, 0.75)
    field.dynamic_sparse = True
    times = torch.rand(64, 1)
    with torch.no_grad():
        at_bin = ((times[:, 0] >= 0.5) & (times[:, 0] < 0.75))
        dynamic = torch.where(at_bin, field.dynamic.density(points, times), 0.0)
        torch.testing.assert_close(field.density(points, times), field.static.density(points) + dynamic)
        torch.testing.assert_close(field(points, torch.ones(64, 3) / 3**0.5, times).extras["dynamic_density"], dynamic)
    assert 0 < int(at_bin.sum()) < 64
    default = build_model(ModelConfig("decomp"), BOX)  # the preset's: empty below 1e-2 a step, from a quarter on
    assert default.field.dynamic_grid.time_bins == 1
    assert default.field.dynamic_grid.absolute and default.field.dynamic_grid.threshold == 1e-2
    assert default.decomposition.dynamic_sparse_from == 0.25
    assert build_model(ModelConfig("decomp", overrides={"dynamic_occupancy": False}), BOX).field.dynamic_grid is None
    assert build_model(ModelConfig("decomp", "shadow"), BOX).field.dynamic_grid is None
    with pytest.raises(InputError, match="shadow"):
        build_model(ModelConfig("decomp", "shadow", overrides={"dynamic_occupancy": True}), BOX)


def test_distortion_terms_train_each_field_from_its_own_weights():
    """``distortion_weight``: while the static field is robust, the distortion of the total density trains the
    dynamic field (the static part is detached there) and the static field's own render has one of its own."""
    torch.manual_seed(0)
    model = build_model(ModelConfig("decomp", overrides={"robust_static": 0.9, "distortion_weight": 1e-2}), BOX)
    out = model(_rays(), randomized=False, background=torch.ones(3))
    losses = model.losses(out, torch.rand(_rays().shape[0], 3, generator=torch.Generator().manual_seed(1)))
    assert losses["distortion"] > 0 and losses["static_distortion"] > 0

    assert _grads(model, losses["distortion"], model.field.static) == 0
    assert _grads(model, losses["distortion"], model.field.dynamic) > 0
    assert _grads(model, losses["static_distortion"], model.field.dynamic) == 0
    assert _grads(model, losses["static_distortion"], model.field.static) > 0
    with torch.no_grad():  # nothing of it when rendering
        assert not model(_rays(), randomized=False).terms


def test_mask_scores():
    truth = torch.zeros(10, 10, dtype=torch.bool)
    truth[:, :5] = True  # half the image
    assert mask_scores(truth, truth)["iou"] == 1.0 and mask_scores(truth, truth)["f1"] == 1.0
    assert mask_scores(~truth, truth)["iou"] == 0.0
    half = torch.zeros_like(truth)
    half[:, :3] = True  # 30 of the 50 true pixels
    scores = mask_scores(half, truth)
    assert scores["iou"] == pytest.approx(30 / 50) and scores["f1"] == pytest.approx(2 * 30 / 80)
    empty = torch.zeros_like(truth)
    assert mask_scores(empty, empty)["iou"] == 1.0 and scores["both_pixels"] == 30


def test_a_dynamic_field_sharing_the_static_space_planes_is_their_product_with_its_time_planes():
    """``dynamic_shares_space``: the dynamic field reads the static field's space planes (one set of parameters,
    trained by both fields' losses) times its own space-time planes; a shape that does not match is refused."""
    from models.planes import sample_plane_product, space_time_inputs
    from models.presets import DECOMP_DYNAMIC

    torch.manual_seed(0)
    shared = {"dynamic_shares_space": True, "dynamic": {**DECOMP_DYNAMIC, "channels": 16}}
    model = build_model(ModelConfig("decomp", overrides=shared), BOX)
    static, dynamic = model.field.static, model.field.dynamic
    assert dynamic.encoding is static.encoding
    separate = build_model(ModelConfig("decomp", overrides={"dynamic": shared["dynamic"]}), BOX)
    own_planes = sum(p.numel() for p in separate.field.dynamic.encoding.parameters())
    assert sum(p.numel() for p in model.parameters()) == sum(p.numel() for p in separate.parameters()) - own_planes
    points, times = torch.rand(50, 3) * 2 - 1, torch.rand(50, 1)
    with torch.no_grad():
        for planes in dynamic.time_planes.planes:
            planes.uniform_(0.5, 1.5)
        time_planes = [[planes] for planes in dynamic.time_planes.planes]
        expected = sample_plane_product(*static.encoding.inputs(points)) * \
            sample_plane_product(time_planes, dynamic.time_planes.coords(points, times * 2 - 1))
        torch.testing.assert_close(sample_plane_product(*space_time_inputs(dynamic.encoding, dynamic.time_planes,
                                                                           points, times)), expected)
    # the dynamic field's density alone trains the shared space planes
    dynamic.density(points, times).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in static.encoding.parameters())
    assert all(p.grad is None for p in static.density_mlp.parameters())
    # a saved model loads back into the shared layout
    copy = build_model(ModelConfig("decomp", overrides=shared), BOX)
    copy.load_state_dict(model.state_dict())
    assert copy.field.dynamic.encoding is copy.field.static.encoding
    with torch.no_grad():
        torch.testing.assert_close(copy.field.dynamic.density(points, times), dynamic.density(points, times))
    with pytest.raises(InputError, match="same levels and channels"):
        build_model(ModelConfig("decomp", overrides={"dynamic_shares_space": True}), BOX)
    with pytest.raises(InputError, match="space-time dynamic field"):
        build_model(ModelConfig("decomp", overrides={**shared, "dynamic_deformation": dict(
            resolutions=(8, 16), channels=4, time_resolution=4, hidden=8)}), BOX)


def test_space_only_render_of_fastdyn_is_the_field_while_its_time_planes_are_one():
    torch.manual_seed(0)
    model = build_model(ModelConfig("fastdyn", "small"), BOX)
    points, dirs = torch.rand(40, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(40, 3), dim=-1)
    space_only = SpaceOnlyField(model.field)
    for time in (0.0, 0.8):
        times = torch.full((40, 1), time)
        assert torch.allclose(space_only(points, dirs, times).rgb, model.field(points, dirs, times).rgb, atol=1e-6)
    with torch.no_grad():
        for planes in model.field.time_planes.planes:
            planes.mul_(1.5)
    assert not torch.allclose(space_only.density(points), model.field.density(points, torch.full((40, 1), 0.8)))
    assert layers_of(model) == ("full", "static") and layers_of(build_model(ModelConfig("decomp"), BOX)) == \
        ("full", "static", "dynamic")


def test_layers_a_model_does_not_have_are_refused():
    fast = build_model(ModelConfig("fast", "small"), BOX)
    with pytest.raises(InputError, match="needs the decomposition model"):
        layer_renderer(fast, "dynamic")
    with pytest.raises(InputError, match="needs the decomposition model"):
        layer_renderer(fast, "static")
    with pytest.raises(InputError, match="unknown layer"):
        layer_renderer(fast, "shadow")
    assert layer_renderer(fast, "full") is fast


def test_synth_writes_the_static_frames_the_moving_sphere_leaves(tmp_path):
    """static/ is every frame without the moving sphere: equal to the video wherever the sphere is not seen (a
    pixel's supersamples away from its silhouette), different where it is."""
    import imageio.v3 as iio
    from scipy.ndimage import binary_dilation

    from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset

    make_synthetic_dataset(SyntheticConfig(num_frames=4, width=48, height=36), tmp_path / "v", show_progress=False)
    for i in range(4):
        frame = iio.imread(tmp_path / "v" / "images" / f"frame_{i:05d}.png").astype(int)
        static = iio.imread(tmp_path / "v" / "static" / f"frame_{i:05d}.png").astype(int)
        mask = iio.imread(tmp_path / "v" / "masks" / f"{i:05d}.png") > 0
        near = binary_dilation(mask, iterations=2)
        assert mask.any() and np.array_equal(frame[~near], static[~near])
        assert np.abs(frame[mask] - static[mask]).mean() > 5


def test_layer_references_are_found_by_name_or_number_and_resized(tmp_path):
    import imageio.v3 as iio

    from pipeline.data.references import LayerReferences

    (tmp_path / "masks").mkdir()
    (tmp_path / "static").mkdir()
    mask = np.zeros((8, 12), np.uint8)
    mask[:4, :6] = 255
    iio.imwrite(tmp_path / "masks" / "00003.png", mask)
    iio.imwrite(tmp_path / "static" / "frame_00003.png", np.full((8, 12, 3), 51, np.uint8))
    refs = LayerReferences.find(tmp_path)
    loaded = refs.load("mask", "frame_00003", 6, 4)
    assert loaded.shape == (4, 6) and loaded.dtype == torch.bool and int(loaded.sum()) == 6
    assert torch.allclose(refs.load("static", "frame_00003", 6, 4), torch.full((4, 6, 3), 0.2))
    assert refs.load("mask", "frame_00004", 6, 4) is None
    (tmp_path / "bare").mkdir()
    assert LayerReferences.find(tmp_path / "bare").missing.keys() == {"mask", "static"}



@pytest.mark.slow
def test_a_short_decomp_run_puts_the_moving_sphere_in_its_dynamic_layer(tmp_path):
    """End to end on a tiny synthetic video (24 frames, 80x60, 300 steps, about a minute): on the held-out test
    frames the dynamic layer's mask overlaps the moving sphere's true mask far above chance. A mask that covers
    the whole image scores IoU = the sphere's share of the pixels (about 1 %); a mask elsewhere scores 0. Two
    seeds gave 0.45 and 0.38."""
    from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset
    from pipeline.evaluate import evaluate
    from pipeline.train import TrainConfig, train

    data = tmp_path / "video"
    make_synthetic_dataset(SyntheticConfig(num_frames=24, width=80, height=60, supersample=1), data,
                           show_progress=False)
    train(TrainConfig(data=str(data), model="decomp", steps=300), tmp_path / "run", show_progress=False)
    metrics = evaluate(tmp_path / "run", "test", 1, show_progress=False)
    width, height = metrics["resolution"]
    chance = sum(e["mask_true_pixels"] for e in metrics["per_image"]) / (width * height * len(metrics["per_image"]))
    assert chance < 0.05
    assert metrics["mask_iou"] > max(0.15, 10 * chance), metrics["mask_iou"]
