"""Which layers a model renders, and the renderer of each: ``full`` always; ``static`` and ``dynamic`` of a
decomposition (:mod:`models.decomposition`), each field alone through the model's grid; ``static`` of a space-time
plane field (``fastdyn``), its K-Planes "space-only" render."""

from __future__ import annotations

from torch import Tensor

from geometry.errors import InputError
from models.decomposition import DecompositionRenderer
from models.fast import FastField
from models.field import FieldOutput, RadianceField
from models.occupancy_renderer import OccupancyRenderer

LAYERS = ("full", "static", "dynamic")


class SpaceOnlyField(RadianceField):
    """K-Planes' "space-only" render of a dynamic plane field (``fastdyn``): its space-time planes read as 1, so
    what is left is what every frame shares, the naive static layer a decomposition is compared with."""

    def __init__(self, field: FastField):
        super().__init__()
        self.field = field

    def forward(self, positions: Tensor, viewdirs: Tensor, times: Tensor | None = None) -> FieldOutput:
        return self.field(positions, viewdirs, None, space_only=True)

    def density(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        return self.field.density(positions, None, space_only=True)


def layer_renderer(renderer, layer: str):
    """The renderer of one ``layer`` (``full``, ``static``, ``dynamic``) of a model, sharing its weights: for a
    decomposition the static or the dynamic field alone through the model's grid; ``static`` of a ``fastdyn``
    model is its space-only render (its own grid). Anything else has no layers but ``full``."""
    if layer not in LAYERS:
        raise InputError(f"unknown layer {layer!r}; choose one of: {', '.join(LAYERS)}")
    if layer not in layers_of(renderer):
        raise InputError(f"--layer {layer} needs the decomposition model (decomp)"
                         f"{' or fastdyn' if layer == 'static' else ''}; this run has only the full render")
    if layer == "full":
        return renderer
    if isinstance(renderer, DecompositionRenderer):
        return renderer.over(renderer.field.static if layer == "static" else renderer.field.dynamic, own_grid=False)
    return renderer.over(SpaceOnlyField(renderer.field), own_grid=True)


def layers_of(renderer) -> tuple[str, ...]:
    """The layers ``renderer`` can render (always ``full``): all three for a decomposition, ``static`` (the
    space-only render) too for an occupancy renderer over a space-time plane field (fastdyn)."""
    if isinstance(renderer, DecompositionRenderer):
        return LAYERS
    field = getattr(renderer, "field", None)
    if isinstance(renderer, OccupancyRenderer) and isinstance(field, FastField) and field.time_planes is not None:
        return ("full", "static")
    return ("full",)
