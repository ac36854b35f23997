"""Named models and presets: ``build_model(ModelConfig, aabb)`` returns a renderer over radiance fields.

Presets trade quality for CPU budget; each is a plain set of values saved in a run's ``config.json``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from torch import Tensor, nn

from geometry.errors import InputError
from models.nerf import NeRFField, NeRFFieldConfig
from models.rendering import HierarchicalRenderer

NERF_PRESETS = {
    # Mildenhall et al. 2020: 8x256, L = 10 / 4, 64 coarse + 128 fine samples.
    "paper": dict(field=dict(width=256, depth=8, skip=4), num_coarse=64, num_fine=128),
    # CPU budgets: narrower and shallower, fewer samples.
    "small": dict(field=dict(width=128, depth=6, skip=3), num_coarse=48, num_fine=64),
    "tiny": dict(field=dict(width=64, depth=4, skip=2), num_coarse=32, num_fine=32),
}


@dataclass(frozen=True)
class ModelConfig:
    name: str = "nerf"
    preset: str = "paper"
    overrides: dict = field(default_factory=dict)  # field values that replace the preset's

    def resolved(self) -> dict:
        presets = {"nerf": NERF_PRESETS}.get(self.name)
        if presets is None:
            raise InputError(f"unknown model {self.name!r}; choose one of: nerf")
        if self.preset not in presets:
            raise InputError(f"unknown preset {self.preset!r} for {self.name}; choose one of: {', '.join(presets)}")
        values = {**presets[self.preset], "field": {**presets[self.preset]["field"]}}
        for key, value in self.overrides.items():
            (values["field"] if key in NeRFFieldConfig.__dataclass_fields__ else values)[key] = value
        return values


def build_model(config: ModelConfig, aabb: Tensor) -> nn.Module:
    values = config.resolved()
    field_config = NeRFFieldConfig(**values["field"])
    coarse = NeRFField(field_config, aabb)
    fine = NeRFField(field_config, aabb) if values["num_fine"] > 0 else None
    return HierarchicalRenderer(coarse, fine, values["num_coarse"], values["num_fine"])


def describe(config: ModelConfig) -> dict:
    return {**asdict(config), "resolved": config.resolved()}
