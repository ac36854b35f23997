"""The decomposition's loss terms and their weights (:class:`DecompositionLoss`, the ``decomp`` preset's), as pure
functions of a batch's renders: the skewed binary entropy, RobustNeRF's trimmed MSE, the dynamic area's plain and
saturated forms, the dynamic colour's smoothness over ray patches, and the schedules of the weights. The model
that renders what they score is :mod:`models.decomposition`; why each term exists is told in its docstring."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geometry import packed_accumulate
from geometry.errors import InputError
from models.rendering import ray_squared_errors

ENTROPY_CLAMP = 1e-6  # H(x) is evaluated on x clamped into [eps, 1 - eps]: finite log and gradient at 0 and 1


def skewed_binary_entropy(share: Tensor, skew: float) -> Tensor:
    """``H(w^k)`` per element, ``H(x) = -(x log x + (1 - x) log(1 - x))`` (nats): 0 at w = 0 and w = 1, its
    peak ``log 2`` at ``w = 2^(-1/k)``."""
    # clamped before the power too: below k = 1 the power's own gradient at 0 is infinite (a NaN after the clamp)
    x = share.clamp(ENTROPY_CLAMP, 1).pow(skew).clamp(ENTROPY_CLAMP, 1 - ENTROPY_CLAMP)
    return -(x * torch.log(x) + (1 - x) * torch.log1p(-x))


def trimmed_mse(prediction: Tensor, target: Tensor, quantile: float, patch: int = 1, share: float = 0.5) -> Tensor:
    """The MSE ``[R, 3]`` over the rays RobustNeRF's trimmed loss keeps: a ray is an outlier when its squared
    error is above its ``quantile`` over the batch; what the prediction cannot explain, beyond that share of the
    rays, does not pull on it. The threshold carries no gradient.

    ``patch`` > 1: the rays come in ``patch x patch`` squares (consecutive, :func:`geometry.sample_patches`), and
    an outlier counts only where at least ``share`` of its square are outliers too: a moving object is a blob of
    outliers, while fine detail the field has not learnt yet (an edge, fur) is a few scattered ones and keeps
    teaching it (RobustNeRF's neighbourhood rule)."""
    error = ray_squared_errors(prediction, target)
    outlier = error > torch.quantile(error.detach(), quantile)
    if patch > 1:
        if error.numel() % (patch * patch):
            raise ValueError(f"{error.numel()} rays are not whole {patch}x{patch} patches")
        squares = outlier.reshape(-1, patch * patch)
        crowded = squares.float().mean(-1, keepdim=True) >= share
        outlier = (squares & crowded).reshape(-1)
    return error[~outlier].mean()


def saturated_area(mask: Tensor, saturation: float | None) -> Tensor:
    """The dynamic layer's area term over a batch's masks ``[R, 1]``: their mean (``saturation`` None), or the
    mean of ``s log(1 + m / s)`` with ``s = saturation``, whose gradient is 1 at ``m = 0``, as the mean's is, and
    ``s / (s + m)`` at ``m``: a faint dynamic haze pays as before, a pixel the dynamic layer wholly covers (an
    object that moves) ``1 + 1 / s`` times less, so a large moving object is not priced out of the dynamic layer
    by its size."""
    if saturation is None:
        return mask.mean()
    if saturation <= 0:
        raise ValueError(f"saturation must be positive or None, got {saturation}")
    return (saturation * torch.log1p(mask.clamp(min=0) / saturation)).mean()


def patch_colour_smoothness(colour: Tensor, mask: Tensor, patch: int, floor: float = 0.05) -> Tensor:
    """How far the dynamic layer's own colour changes between neighbouring pixels, over rays that come in
    ``patch x patch`` squares, row by row (:func:`geometry.sample_patches`): ``colour [R, 3]`` is the layer's
    premultiplied colour (``sum_i w_d,i c_d,i``) and ``mask [R, 1]`` its opacity; its own colour is their ratio
    (the mask clamped to ``floor``). Each horizontal and vertical pair of a square counts its squared difference
    (summed over channels) by the smaller of the pair's masks, held fixed; the mean over every pair.

    Why: at a pixel the moving object only partly covers, the render fits the blend with any dynamic opacity whose
    colour makes up the rest (a lower opacity with a colour darker or lighter than the object's). The area term
    prefers the lowest, so the silhouette's edge pixels fall under the mask's threshold. An object's colour
    changes slowly across its surface: asking the edge pixel's colour to match its neighbour inside the object
    leaves it the opacity that blend needs."""
    if patch < 2:
        raise ValueError(f"the colour smoothness compares neighbours within ray patches; patch is {patch}")
    if colour.shape[0] % (patch * patch):
        raise ValueError(f"{colour.shape[0]} rays are not whole {patch}x{patch} patches")
    own = (colour / mask.clamp(min=floor)).reshape(-1, patch, patch, 3)
    weight = mask.detach().clamp(0, 1).reshape(-1, patch, patch, 1)
    across = torch.minimum(weight[:, :, 1:], weight[:, :, :-1]) * (own[:, :, 1:] - own[:, :, :-1]).square()
    down = torch.minimum(weight[:, 1:], weight[:, :-1]) * (own[:, 1:] - own[:, :-1]).square()
    return torch.cat([across.sum(-1).reshape(-1), down.sum(-1).reshape(-1)]).mean()


def own_colour_error(colour: Tensor, mask: Tensor, target: Tensor, power: float = 0.0,
                     weight: Tensor | None = None) -> Tensor:
    """How far the dynamic layer, seen as opaque, is from the pixel: the mean over rays of
    ``m^p |C_d - m t|^2`` (summed over channels), ``C_d [R, 3]`` its premultiplied colour, ``m [R, 1]`` its mask
    (held fixed), ``t [R, 3]`` the pixel's colour and ``p`` the ``power``; that is ``m^(p + 2) |c_d - t|^2`` with
    ``c_d = C_d / m`` its own colour.

    Why: where a moving object covers a pixel against a bright background, the render fits the pixel with a full
    opacity and the object's colour, or with a fainter, darker dynamic layer and the background showing through
    (the colour-opacity trade); the area term prefers the fainter, and the mask falls under its threshold inside
    the object. Asking the dynamic layer's own colour to be the pixel's leaves the fit only the opaque solution:
    ``C_d = m t`` and the render ``C_d + (1 - m) c_behind = t`` together give ``m = 1`` wherever what is behind
    differs from the pixel. The renderer hands ``C_d`` over with the sample weights held fixed, so the term moves
    the dynamic colour only: through the weights it would also thin the dynamic layer wherever its colour is not
    yet the pixel's (early in training, the moving object first).

    What it costs: a correction of a static surface the static field has not learnt yet cannot be faint in the
    pixel's own colour (``m (t - b)`` with ``c_d = t`` is the whole residual only at ``m = 1``), so the term turns
    such corrections opaque, false pixels of the mask (docs/experiments.md, session 48). ``power`` > 0 weighs
    fainter layers less (``m^(p + 2)``); ``weight [R, 1]`` (held fixed) scales each ray's error, e.g. by
    :func:`occluding_share`, so that only a dynamic layer in front of what is behind it is asked to be opaque,
    not one that lies at a static surface."""
    m = mask.detach().clamp(0, 1)
    error = (colour - m * target).square().sum(-1)
    if power != 0:
        error = m[:, 0] ** power * error
    if weight is not None:
        error = weight.detach()[:, 0] * error
    return error.mean()


def occluding_share(static_weights: Tensor, behind: Tensor, ray_ids: Tensor, num_rays: int) -> Tensor:
    """``[R, 1]``: the share of each ray's static render that lies well behind its dynamic layer, with what the
    static field leaves to the background: ``1 - sum_i w_s,i [not behind_i]``, ``static_weights [M]`` the static
    field's own weights (as if alone on the ray) and ``behind [M]`` whether a sample lies beyond the dynamic
    layer's depth by the margin. 1 for a moving object in front of the background or a far surface; near 0 for a
    dynamic layer at a static surface (a correction of it, faint as it may be)."""
    near = packed_accumulate(static_weights * (~behind).to(static_weights), ray_ids, num_rays)
    return (1.0 - near).clamp(0, 1)


def masked_mse(prediction: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """The MSE ``[R, 3]`` with each ray weighted by ``1 - mask [R, 1]`` (the share of the pixel the dynamic layer
    does not cover), over the rays' total weight: the static field's loss once the dynamic field holds what moves."""
    weight = (1.0 - mask.clamp(0, 1))[:, 0]
    return (weight * ray_squared_errors(prediction, target)).sum() / weight.sum().clamp(min=1e-6)


def trim_quantile(loss: "DecompositionLoss", progress: float) -> float:
    """The robust static field's trim quantile at ``progress`` in [0, 1]: ``robust_static``, or with
    ``robust_final`` > 0 the straight line from it to ``robust_final``."""
    if loss.robust_final <= 0:
        return loss.robust_static
    return loss.robust_static + (loss.robust_final - loss.robust_static) * min(max(progress, 0.0), 1.0)


def ramped(weight: float, start_fraction: float, progress: float) -> float:
    """``weight * start_fraction^(1 - progress)``: ``start_fraction * weight`` at the start of training, rising
    exponentially to ``weight`` at its end (``start_fraction`` 1: constant)."""
    return weight * start_fraction ** (1.0 - min(max(progress, 0.0), 1.0))


@dataclass(frozen=True)
class DecompositionLoss:
    """The decomposition's loss weights (the model's preset)."""
    entropy: float = 1e-3  # skewed binary entropy of the dynamic share, at the end of the ramp
    entropy_skew: float = 2.0  # k in H(w^k)
    entropy_ramp: float = 1e-2  # the entropy weight starts at this fraction of its final value (1: no ramp)
    dynamic_area: float = 1e-3  # mean dynamic mask (the share of the image the dynamic layer takes)
    dynamic_area_until: float = 1.0  # the area term weighs nothing from this fraction of training on
    dynamic_area_saturation: float | None = None  # None: the mean mask; > 0: saturated_area's log form
    # > 0: patch_colour_smoothness of the dynamic layer's own colour between neighbouring rays (needs the rays in
    # patches: robust_patch >= 2)
    dynamic_colour_smoothness: float = 0.0
    # > 0: the squared difference between the dynamic colour at each sample and at a point a finest dynamic cell
    # away (Gaussian), weighted by the sample's dynamic weight (held fixed), per ray: the colour of what moves
    # is smooth in space, so a silhouette's edge keeps the opacity its blend needs (see patch_colour_smoothness)
    dynamic_colour_jitter: float = 0.0
    # > 0: own_colour_error, the dynamic layer's own colour against the pixel's where it covers it (weighted by
    # its mask squared): the opaque object, not a fainter darker layer with the background showing through
    dynamic_own_colour: float = 0.0
    dynamic_own_colour_power: float = 0.0  # p in own_colour_error: its weight m^(p + 2)
    dynamic_own_colour_from: float = 0.0  # the own colour term weighs nothing before this fraction of training
    # > 0: each ray's own colour error weighted by its occluding_share, a sample "behind" the dynamic layer when
    # beyond its depth by this many cells of the renderer's grid (0: every ray counts alike)
    dynamic_own_colour_margin: float = 0.0
    shadow: float = 1e-1  # rendered squared shadow (with the shadow field only)
    persistence: float = 0.0  # > 0: the dynamic opacity that is there at two times (see DecompositionRenderer)
    mask_entropy: float = 0.0  # skewed binary entropy of each pixel's mask (D²NeRF's pixel blend loss), ramped too
    mask_entropy_skew: float | None = None  # its k; None: entropy_skew's
    # the static opacity in front of (or at) what the dynamic field shows, sum_i T_i alpha_s,i sum_{j>=i} w_d,j
    # (T and the dynamic weights held fixed): what moves is not seen through a static haze
    veil: float = 0.0
    veil_from: float = 0.0  # the veil weighs nothing before this fraction of training (while the dynamic field
    # still spreads over the whole scene, a veil from the start empties the static field: screen veil_1e-1, s36)
    static_delay: float = 0.0  # the static field learns nothing over this first fraction of training
    # with a dynamic occupancy grid (DecomposedField.dynamic_grid): from this fraction of training on, the dynamic
    # field is looked up only in the grid's occupied cells; before it, everywhere, so it can take what moves
    dynamic_sparse_from: float = 0.0
    # in (0, 1): the static field learns from its own render only, on the rays whose error is below this quantile
    # of the batch's (RobustNeRF's trimmed loss); the full render trains the dynamic field alone. 0: off
    robust_static: float = 0.0
    # > 0: the trim's quantile rises linearly over training from robust_static to this (a tenth of the rays trimmed
    # finds what moves; late in training a fixed tenth is also the fine detail the static field has yet to learn)
    robust_final: float = 0.0
    robust_until: float = 1.0  # the robust static field lasts this first fraction of training; then both fields
    # learn from the full render, as without it (the dynamic field holds what moves by then)
    robust_patch: int = 1  # > 1: training rays in squares of this side; an outlier is trimmed only in a crowd of them
    robust_share: float = 0.5  # the share of a square's rays that must be outliers for any of them to be trimmed
    # from this fraction of training on, the static field's rays are weighted by 1 - the dynamic mask instead of
    # trimmed (the trim found what moves; it would keep dropping the hardest detail too). 1: never
    robust_release: float = 1.0

    def __post_init__(self) -> None:
        if self.dynamic_area_saturation is not None and not self.dynamic_area_saturation > 0:
            raise InputError(f"dynamic_area_saturation must be positive (or null for the area's plain mean), got "
                             f"{self.dynamic_area_saturation}")
        if self.dynamic_colour_smoothness < 0:
            raise InputError(f"dynamic_colour_smoothness must be 0 (off) or positive, got "
                             f"{self.dynamic_colour_smoothness}")
        for name in ("entropy_skew", "mask_entropy_skew"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise InputError(f"{name} must be positive (k in H(w^k)), got {value}")
        if self.dynamic_own_colour < 0:
            raise InputError(f"dynamic_own_colour must be 0 (off) or positive, got {self.dynamic_own_colour}")
        if self.dynamic_own_colour_margin < 0:
            raise InputError(f"dynamic_own_colour_margin must be 0 (off) or positive (grid cells), got "
                             f"{self.dynamic_own_colour_margin}")
        if self.dynamic_own_colour_power < 0:
            raise InputError(f"dynamic_own_colour_power must be 0 or positive (the mask's power that weights the "
                             f"term), got {self.dynamic_own_colour_power}")
        if self.dynamic_colour_jitter < 0:
            raise InputError(f"dynamic_colour_jitter must be 0 (off) or positive, got {self.dynamic_colour_jitter}")
        if self.dynamic_colour_smoothness > 0 and (self.robust_patch < 2 or self.robust_static <= 0):
            raise InputError("dynamic_colour_smoothness compares neighbouring rays, which come in patches only with "
                             "robust_static > 0 and robust_patch >= 2; set those, or dynamic_colour_smoothness 0")

    @property
    def pixel_entropy_skew(self) -> float:
        """The mask entropy's k: its own when given, else the per-sample entropy's."""
        return self.entropy_skew if self.mask_entropy_skew is None else self.mask_entropy_skew
