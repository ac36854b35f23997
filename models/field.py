"""The one radiance-field interface that static, time-input and deformation models implement.

A field maps sample positions ``[..., 3]`` (world space), unit view directions ``[..., 3]`` and optional
times ``[..., 1]`` in [0, 1] to a density ``[...]`` (>= 0) and a colour ``[..., 3]`` in [0, 1], plus any
extra tensors a loss needs (e.g. a deformation). Renderers, the trainer and the evaluator see only this.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor, nn


@dataclass
class FieldOutput:
    density: Tensor  # [...]
    rgb: Tensor  # [..., 3]
    extras: dict[str, Tensor] = field(default_factory=dict)


class RadianceField(nn.Module):
    """Subclasses implement :meth:`forward`; :meth:`density` defaults to it with a dummy direction."""

    uses_time: bool = False

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> FieldOutput:
        raise NotImplementedError

    def density(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        """Density only ``[...]`` (occupancy-grid updates); fields with a cheaper path override this."""
        viewdirs = positions.new_zeros(positions.shape).select(-1, 0).unsqueeze(-1).expand_as(positions)
        return self.forward(positions, viewdirs, times).density
