"""``fast``: the CPU-first static field. Multi-resolution tri-plane features, a tiny density MLP and a tiny
colour MLP conditioned on the view direction; rendered by marching through an occupancy grid.

density = exp(raw + density_bias) (instant-ngp's activation, clamped for safety); the negative bias starts the
field nearly transparent, so the occupancy grid prunes empty space from the first updates on instead of
marching every cell until the field has learnt it. colour = sigmoid(MLP(features, gamma_2(d))).

``fastdyn`` is the same field with ``time_resolution`` set: each level's three space planes are multiplied by
three space-time planes (x,t), (y,t), (z,t) (K-Planes' factorisation), which start at exactly 1, so the dynamic
field begins as the static one and its time planes learn only what changes. Why it should be fast on a CPU:
the work per sample is a dozen bilinear lookups and two tiny MLPs (no 8x256 MLP per sample, no deformation
network), and the marching, occupancy grid and early termination of ``fast`` keep the samples per ray low: a
moving object occupies the grid only where it is in each stretch of the clip (``time_bins``: eight in
``fastdyn``'s preset; one grid would hold the union of every place it visits). Temporal smoothness (a second
difference along the time planes) ties neighbouring times together where a monocular video sees each time from
one camera only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geometry.boxes import normalize_to_box
from geometry.errors import InputError
from models import fused
from models.encodings import PositionalEncoding
from models.field import FieldOutput, RadianceField, require_times
from models.mlp import MLP
from models.planes import TimePlanes, TriPlaneEncoding, sample_plane_product, space_time_inputs


@dataclass(frozen=True)
class FastFieldConfig:
    resolutions: tuple[int, ...] = (32, 64, 128, 256, 512)
    channels: int = 8
    hidden: int = 64
    geometry_features: int = 15
    direction_frequencies: int | None = 2  # None: colour does not depend on the view direction (a Lambertian field)
    density_bias: float = -1.0
    precision: str = "fp32"  # "bf16": MLP matmuls under bfloat16 autocast (weights stay float32)
    # set: dynamic, K-Planes' (x,t) (y,t) (z,t) planes with this many time cells (one count, or one per level)
    time_resolution: int | tuple[int, ...] | None = None
    time_centred: bool = False  # time cells at the centres of equal stretches of the clip (TimePlanes' centred)
    color_padding: float = 0.0  # > 0: Mip-NeRF's widened sigmoid, colour in (-p, 1 + p) (see color_activation)
    color_leak: float = 0.0  # > 0: colour logits beyond +-LIVE_LOGIT get this slope back (see color_activation)
    time_smooth_ends: bool = False  # the temporal smoothness also at the clip's end cells (TimePlanes' smooth_ends)
    # set: the space-time planes of the finer levels have at most this many cells in space (the level's space
    # planes keep theirs): fine detail is static, shared by every frame's view, and moves only as coarse cells
    time_max_resolution: int | None = None
    # > 0: the colour MLP also outputs this many values in [0, 1] (sigmoid), as ``extras["aux"] [..., k]`` (the
    # decomposition's dynamic field carries its shadow there)
    aux_outputs: int = 0
    # > 0: coarse to fine, the finer plane levels come on one after another over this fraction of training (see
    # level_weights); 0: every level from the start
    level_ramp: float = 0.0


LIVE_LOGIT = 10.0  # colour logits beyond +-10 are as good as saturated; color_activation's leak starts there


def color_activation(raw: Tensor, padding: float = 0.0, leak: float = 0.0) -> Tensor:
    """``sigmoid(raw)`` stretched to ``(-padding, 1 + padding)`` (Mip-NeRF's widened sigmoid). A plain sigmoid
    reaches black or white only at an infinite logit, so a dark object keeps pushing its logits down, and
    Adam, whose steps do not shrink with the gradient, can drive them into the flat tail, where the colour
    learns nothing more (hellwarrior, 15 minutes: every dense point's colour below 1e-12, a grey render);
    widened, black is a finite logit, log(p / (1 + p)), with a live gradient on both sides.

    Widening alone did not keep them out of the tail: another hellwarrior run ended with its dense points'
    logits between -100 and -24 (colour -p, a black figure, 22.26 dB), where a step that overshoots black finds no
    gradient back. ``leak`` > 0 adds ``leak * (raw - clamp(raw, -LIVE_LOGIT, LIVE_LOGIT))``: nothing inside the
    live range (sigmoid(10) is 4.5e-5 from white), and beyond it a slope of ``leak``, so a logit past the range
    has a colour too dark (or too bright) by its excess and a gradient that brings it back."""
    rgb = torch.sigmoid(raw)
    rgb = rgb if padding == 0 else rgb * (1 + 2 * padding) - padding
    return rgb if leak == 0 else rgb + leak * (raw - raw.clamp(-LIVE_LOGIT, LIVE_LOGIT))


def level_weights(levels: int, progress: float, ramp: float) -> list[float]:
    """Each plane level's weight at ``progress`` in [0, 1] of training, coarse to fine: the coarsest level is
    always on (1); the others ramp from 0 to 1 one after another, the finest reaching 1 at ``progress = ramp``
    (level ``l`` ramps over ``[(l - 1), l] * ramp / (levels - 1)``). A level at 0 neither shapes the field nor
    learns, so the first steps fit what the coarse cells, each seen by many cameras, can hold, and the fine cells
    add only what is left (as HexPlane and TiNeuVox grow their grids during training). ``ramp`` 0: all 1."""
    if ramp <= 0 or levels == 1:
        return [1.0] * levels
    position = progress / ramp * (levels - 1)
    return [1.0] + [min(1.0, max(0.0, position - (level - 1))) for level in range(1, levels)]


def capped(resolutions: tuple[int, ...], cap: int | None) -> tuple[int, ...]:
    """Each resolution, at most ``cap`` (None: unchanged)."""
    return tuple(resolutions) if cap is None else tuple(min(r, cap) for r in resolutions)


class FastField(RadianceField):
    def __init__(self, config: FastFieldConfig, aabb: Tensor):
        super().__init__()
        self.config = config
        self.register_buffer("aabb", aabb.clone().float())
        self.encoding = TriPlaneEncoding(tuple(config.resolutions), config.channels)
        self.time_planes = None if config.time_resolution is None else \
            TimePlanes(capped(config.resolutions, config.time_max_resolution), config.channels,
                       config.time_resolution, config.time_centred, config.time_smooth_ends)
        self.density_mlp = MLP(self.encoding.out_dim, 1 + config.geometry_features, config.hidden, depth=1)
        self.direction_encoding = None if config.direction_frequencies is None else \
            PositionalEncoding(3, config.direction_frequencies, include_input=True)
        directions = 0 if self.direction_encoding is None else self.direction_encoding.out_dim
        self.color_mlp = MLP(config.geometry_features + directions, 3 + config.aux_outputs, config.hidden, depth=2)
        # per plane feature, its level's weight (level_weights); not saved: a trained field has every level on
        self.register_buffer("feature_weights", torch.ones(self.encoding.out_dim), persistent=False)
        self.ramping = False  # some level is below 1: the features are weighted
        # passes without gradients in the compiled kernels where they can run (_fused); False: torch's ops
        self.compiled_passes = True

    def share_space_planes(self, other: "FastField") -> None:
        """Read the space planes of ``other`` (the same parameters, trained by both fields) instead of this field's
        own; its space-time planes stay its own. A decomposition's dynamic field so becomes K-Planes' product of the
        static field's space planes and its own time planes, as ``fastdyn`` is of its own. Raises ``InputError``
        unless both fields have the same plane levels and channels."""
        if self.time_planes is None:
            raise InputError("only a space-time field (time_resolution set) can share another field's space planes")
        mine, theirs = self.encoding, other.encoding
        if (mine.resolutions, mine.channels) != (theirs.resolutions, theirs.channels):
            raise InputError(f"sharing space planes needs the same levels and channels in both fields: "
                             f"{mine.resolutions} x {mine.channels} against {theirs.resolutions} x {theirs.channels}")
        self.encoding = theirs

    def before_step(self, progress: float) -> None:
        """Set the plane levels' weights for training at ``progress`` (``level_ramp``; nothing without it)."""
        if self.config.level_ramp <= 0:
            return
        weights = level_weights(len(self.config.resolutions), progress, self.config.level_ramp)
        self.feature_weights.copy_(torch.tensor(weights).repeat_interleave(self.config.channels))
        self.ramping = min(weights) < 1.0

    def _autocast(self, like: Tensor) -> torch.autocast:
        return torch.autocast(like.device.type, dtype=torch.bfloat16, enabled=self.config.precision == "bf16")

    def _fused(self, mlp: MLP, like: Tensor) -> bool:
        """Whether a pass through ``mlp`` runs in the compiled kernels without gradients (:mod:`models.fused`'s
        ``plane_mlp`` and ``mlp``): none wanted, float32, and the kernels can run it."""
        return self.compiled_passes and self.config.precision == "fp32" and fused.mlp_usable(mlp, like)

    def _geometry(self, positions: Tensor, times: Tensor | None, space_only: bool = False,
                  known: Tensor | None = None, with_features: bool = True) -> tuple[Tensor, Tensor, Tensor | None]:
        """Density ``[...]``, the geometry features ``[..., F]`` and the plane features ``[N, E]`` they come from
        (None without ``with_features`` in a compiled pass); ``known``: those plane features from an earlier pass
        (see :meth:`density_and_encoding`)."""
        shape = positions.shape[:-1]
        normalized = normalize_to_box(positions.reshape(-1, 3), self.aabb)
        if self.time_planes is None or space_only:  # space_only: the space-time planes read as 1 (K-Planes)
            inputs = self.encoding.inputs(normalized)
        else:  # the six-plane product: space planes x space-time planes, per level
            inputs = space_time_inputs(self.encoding, self.time_planes, normalized,
                                       require_times(times, "the dynamic fast field"))
        scale = self.feature_weights if self.ramping else None
        planes = [p for sets in inputs[0] for p in sets]
        if known is None and self._fused(self.density_mlp, normalized) and fused.usable(planes, inputs[1]):
            # without gradients: the planes straight into the MLP in one compiled pass (models.fused.plane_mlp)
            raw, features = fused.plane_mlp(*inputs, self.density_mlp, scale, return_features=with_features)
        else:
            features = sample_plane_product(*inputs, known=None if known is None else known.reshape(-1, known.shape[-1]))
            with self._autocast(positions):
                raw = self.density_mlp(features if scale is None else features * scale).float()
        density = torch.exp((raw[:, 0] + self.config.density_bias).clamp(max=15.0))
        # The field is the box: outside it the planes would repeat their border, so there is nothing there.
        density = torch.where((normalized.abs() <= 1).all(dim=-1), density, torch.zeros_like(density))
        return density.reshape(shape), raw[:, 1:].reshape(*shape, raw.shape[-1] - 1), features

    def _raw(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None, space_only: bool = False,
             known: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Density ``[...]`` and the colour MLP's whole raw output ``[..., 3 + aux_outputs]``."""
        density, geometry, _ = self._geometry(positions, times, space_only, known, with_features=False)
        return density, self._color_raw(geometry, viewdirs)

    def _color_raw(self, geometry: Tensor, viewdirs: Tensor) -> Tensor:
        """The colour MLP's raw output ``[..., 3 + aux_outputs]`` from the geometry features ``[..., F]``."""
        with self._autocast(geometry):
            inputs = geometry if self.direction_encoding is None else \
                torch.cat([geometry, self.direction_encoding(viewdirs)], dim=-1)
            if self._fused(self.color_mlp, inputs):
                return fused.mlp(self.color_mlp, inputs.reshape(-1, inputs.shape[-1])).reshape(
                    *inputs.shape[:-1], self.color_mlp.out_dim)
            return self.color_mlp(inputs).float()

    def _output(self, density: Tensor, raw: Tensor) -> FieldOutput:
        rgb = color_activation(raw[..., :3], self.config.color_padding, self.config.color_leak)
        extras = {"aux": torch.sigmoid(raw[..., 3:])} if self.config.aux_outputs else {}
        return FieldOutput(density=density, rgb=rgb, extras=extras)

    def logits(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Density ``[...]`` and the colour logits ``[..., 3]``, before :func:`color_activation`."""
        density, raw = self._raw(positions, viewdirs, times)
        return density, raw[..., :3]

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None,
                space_only: bool = False, encoding: Tensor | None = None) -> FieldOutput:
        """``space_only``: a dynamic field's K-Planes "space-only" render, its space-time planes read as 1 (no
        time needed), what is the same in every frame. ``encoding``: the plane features at these points from
        :meth:`density_and_encoding`, the planes unchanged since: the same output and gradients, without a
        second plane lookup."""
        return self._output(*self._raw(positions, viewdirs, times, space_only, encoding))

    def density(self, positions: Tensor, times: Tensor | None = None, space_only: bool = False) -> Tensor:
        return self._geometry(positions, times, space_only, with_features=False)[0]

    def density_and_geometry(self, positions: Tensor, times: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Density ``[...]`` and the geometry features ``[..., F]`` that the colour reads: a renderer that has
        them from its density pass shades with :meth:`from_geometry` without a second plane lookup."""
        return self._geometry(positions, times, with_features=False)[:2]

    def density_and_encoding(self, positions: Tensor, times: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Density ``[...]`` and the plane features ``[..., E]`` it was computed from: a training step's pass
        without gradients hands them to :meth:`forward` (``encoding``) for the samples it keeps."""
        density, _, features = self._geometry(positions, times)
        return density, features.reshape(*positions.shape[:-1], features.shape[-1])

    def from_geometry(self, density: Tensor, geometry: Tensor, viewdirs: Tensor) -> FieldOutput:
        """What :meth:`forward` gives, from :meth:`density_and_geometry`'s outputs at the same points."""
        return self._output(density, self._color_raw(geometry, viewdirs))

    def regularizers(self, names: set[str]) -> dict[str, Tensor]:
        """``tv`` of the space planes; ``time_smoothness``, ``time_staticness`` and ``time_tv`` (along space) of
        the space-time planes (a static field has none)."""
        values = {}
        if "tv" in names:
            values["tv"] = self.encoding.total_variation()
        if self.time_planes is not None:
            if "time_smoothness" in names:
                values["time_smoothness"] = self.time_planes.smoothness()
            if "time_staticness" in names:
                values["time_staticness"] = self.time_planes.staticness()
            if "time_tv" in names:
                values["time_tv"] = self.time_planes.total_variation()
        return values


def set_compiled_passes(module: torch.nn.Module, on: bool) -> int:
    """Switch every fast field in ``module`` to the compiled passes without gradients (``on``) or torch's ops;
    returns how many fields there were (benchmarks compare the two)."""
    fields = [m for m in module.modules() if isinstance(m, FastField)]
    for field in fields:
        field.compiled_passes = on
    return len(fields)
