"""Dynamic radiance fields. Time rides on the ray record (``times [..., 1]`` in [0, 1]), so they plug in behind
the same :class:`RadianceField` interface and renderers as the static ones.

- ``tnerf`` is :class:`models.nerf.NeRFField` with ``time_frequencies`` set: gamma(x) ++ gamma_t(t) into one
  MLP (the straightforward 6-D extension; the view direction enters the colour head as before).
- ``dnerf`` (Pumarola et al. 2021) is :class:`DeformedField`: a :class:`DeformationField`
  Psi_t(gamma(x), gamma(t)) -> dx, exactly zero at t = 0, wrapped around a canonical static field
  Psi_x(gamma(x + dx), gamma(d)) -> (c, sigma). The canonical field is any static field: composition, no copy.
- ``fastdef`` is the same :class:`DeformedField` with the CPU-first parts: a :class:`GridDeformation` (K-Planes'
  six planes at coarse resolutions, space planes times space-time planes, and a one-layer MLP -> dx) around the
  static ``fast`` field, rendered through the occupancy grid. Why: ``fastdyn`` must re-learn a moving part's
  texture in every stretch of time, each seen by a few cameras only; through a deformation every frame's view
  trains one canonical texture, and only the motion, smooth and low-frequency, is stored per time.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geometry.boxes import normalize_to_box
from geometry.errors import InputError
from geometry.triangulation import hat_weights
from models.encodings import PositionalEncoding
from models.field import FieldOutput, RadianceField, encode_time, require_times, summed_regularizers
from models.mlp import MLP
from models.occupancy_renderer import OccupancyRenderer
from models.planes import TimePlanes, TriPlaneEncoding, mean_squared_second_difference, space_time_features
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

    def regularizers(self, names: set[str]) -> dict[str, Tensor]:
        """None: D-NeRF trains its deformation by the photometric loss alone."""
        return {}


@dataclass(frozen=True)
class GridDeformationConfig:
    resolutions: tuple[int, ...] = (32, 64, 128)
    channels: int = 8
    time_resolution: int = 32
    hidden: int = 64


class GridDeformation(nn.Module):
    """dx ``[..., 3]`` (world units) from plane features: per level, the space planes' product times the
    space-time planes' (:class:`models.planes.TimePlanes`, which start at 1), then a one-hidden-layer MLP whose
    output layer starts at zero, so training begins from the canonical scene. The canonical space is free (it
    is not tied to t = 0 as D-NeRF's is): whatever shape the clip's frames agree on best."""

    def __init__(self, config: GridDeformationConfig, aabb: Tensor):
        super().__init__()
        self.config = config
        self.register_buffer("aabb", aabb.clone().float())
        self.space = TriPlaneEncoding(tuple(config.resolutions), config.channels)
        self.time = TimePlanes(tuple(config.resolutions), config.channels, config.time_resolution)
        self.mlp = MLP(self.space.out_dim, 3, config.hidden, depth=1)
        nn.init.zeros_(self.mlp.output.weight)
        nn.init.zeros_(self.mlp.output.bias)

    def forward(self, positions: Tensor, times: Tensor) -> Tensor:
        normalized = normalize_to_box(positions.reshape(-1, 3), self.aabb)
        features = space_time_features(self.space, self.time, normalized, times)
        half_extent = (self.aabb[1] - self.aabb[0]) / 2  # predicted in box units, applied in world units
        return (self.mlp(features) * half_extent.to(positions)).reshape(positions.shape)

    def regularizers(self, names: set[str]) -> dict[str, Tensor]:
        """The deformation's temporal terms on its time planes (``time_smoothness``, ``time_staticness``)."""
        terms = {"time_smoothness": self.time.smoothness, "time_staticness": self.time.staticness}
        return {name: terms[name]() for name in names if name in terms}


class TrackDeformation(nn.Module):
    """One translation per time, shared by every point: ``dx(x, t) = -p(t)``, the path ``p`` piecewise linear
    through ``knots`` positions (world units, starting at 0) spaced evenly over the clip. A rigid motion prior for
    a moving object seen by one camera a time: one shape for every time, whose size in each frame ties its depth,
    where a field with a density per time can put each frame's copy anywhere along that frame's rays (a smooth
    path alone cannot: bench/path_triangulation.py). Learnt from rest, the path does not find a motion larger
    than the object (the decomposition's screen ``track_8``, docs/experiments.md)."""

    def __init__(self, knots: int):
        super().__init__()
        if knots < 2:
            raise InputError(f"a track needs at least 2 knots, got {knots}")
        self.knots = nn.Parameter(torch.zeros(knots, 3))

    def position(self, times: Tensor) -> Tensor:
        """``times [N]`` in [0, 1] -> the path's positions ``[N, 3]``."""
        return hat_weights(times, len(self.knots)) @ self.knots

    def forward(self, positions: Tensor, times: Tensor) -> Tensor:
        path = self.position(times.reshape(-1).to(self.knots)).to(positions)
        return -path.expand(positions.reshape(-1, 3).shape).reshape(positions.shape)

    def regularizers(self, names: set[str]) -> dict[str, Tensor]:
        """``time_smoothness``: the mean squared second difference of the knots (a path without jerks)."""
        if "time_smoothness" not in names or len(self.knots) < 3:
            return {}
        return {"time_smoothness": mean_squared_second_difference(self.knots, dim=0)}


class DeformedField(RadianceField):
    """A canonical field seen through a deformation: ``field(x, d, t) = canonical(x + dx(x, t), d, t)``. The
    canonical field is static (it ignores t) for dnerf and fastdef; a dynamic one (fastdef with the field's
    ``time_resolution`` set) adds what a motion cannot explain, such as a change of colour."""

    def __init__(self, canonical: RadianceField, deformation: DeformationField | GridDeformation | TrackDeformation):
        super().__init__()
        self.canonical, self.deformation = canonical, deformation

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> FieldOutput:
        offset = self.deformation(positions, require_times(times, "the deformation field"))
        out = self.canonical(positions + offset, viewdirs, times)
        out.extras["deformation"] = offset
        return out

    def density(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        offset = self.deformation(positions, require_times(times, "the deformation field"))
        return self.canonical.density(positions + offset, times)

    def before_step(self, progress: float) -> None:
        self.canonical.before_step(progress)

    def regularizers(self, names: set[str]) -> dict[str, Tensor]:
        """Each named regulariser summed over the parts that have it (the canonical field's TV, the
        deformation's temporal terms)."""
        return summed_regularizers((self.canonical, self.deformation), names)


def canonical_renderer(renderer: HierarchicalRenderer | OccupancyRenderer
                       ) -> HierarchicalRenderer | OccupancyRenderer:
    """The same renderer (shared weights) over the canonical fields of a deformation model: the scene as the
    canonical space holds it, with no deformation at all (for D-NeRF, by construction, the scene at t = 0).
    An occupancy renderer gets a grid of its own, probed from the canonical density: the model's grid holds
    where things are over the clip in world space, not where the canonical scene is."""
    if isinstance(renderer, OccupancyRenderer) and isinstance(renderer.field, DeformedField):
        return renderer.over(renderer.field.canonical, own_grid=True)
    if not isinstance(renderer, HierarchicalRenderer) or \
            not all(isinstance(f, DeformedField) for f in (renderer.coarse, renderer.fine) if f is not None):
        raise InputError("only deformation models (dnerf, fastdef) have a canonical scene to render")
    fine = renderer.fine.canonical if renderer.fine is not None else None
    return HierarchicalRenderer(renderer.coarse.canonical, fine, renderer.num_coarse, renderer.num_fine)
