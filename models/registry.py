"""The model registry: one :class:`ModelSpec` per model, the only place that knows the models by name.

``build_model(ModelConfig, aabb)`` returns a renderer over radiance fields; the CLI's ``--model`` choices, the
"is this model dynamic" and "has it a deformation" checks and the reports read the specs. Adding a model is one
new spec in :data:`MODELS` (and its presets in :mod:`models.presets`), no other edit.
"""

from __future__ import annotations

from collections.abc import Callable
from copy import deepcopy
from dataclasses import asdict, dataclass, field, fields

from torch import Tensor, nn

from geometry.boxes import enclosing_cube
from geometry.errors import InputError
from models.decomposition import DecomposedField, DecompositionRenderer
from models.decomposition_losses import DecompositionLoss
from models.dynamic import (
    DeformationConfig,
    DeformationField,
    DeformedField,
    GridDeformation,
    GridDeformationConfig,
    TrackDeformation,
)
from models.fast import FastField, FastFieldConfig
from models.nerf import NeRFField, NeRFFieldConfig
from models.occupancy import OccupancyGrid
from models.occupancy_renderer import OccupancyRenderer
from models.presets import PRESETS
from models.rendering import HierarchicalRenderer, LossConfig


@dataclass(frozen=True)
class ModelSpec:
    name: str
    summary: str  # one line, for --help
    field_config: type  # the field's config dataclass: its fields are the keys of a preset's "field"
    presets: dict[str, dict]  # name -> values (models.presets)
    default_preset: str
    build: Callable[[dict, Tensor], nn.Module]  # (resolved preset values, scene box [2, 3]) -> renderer
    dynamic: bool = False  # needs frame times
    has_deformation: bool = False  # a canonical scene seen through a deformation (--canonical renders it)
    layered: bool = False  # static and dynamic layers and a dynamic mask (eval writes them, --layer renders one)


def _hierarchical(deformed: bool) -> Callable[[dict, Tensor], nn.Module]:
    """NeRF's coarse + fine renderer over MLP fields (each with its own deformation network, as D-NeRF)."""
    def build(values: dict, aabb: Tensor) -> nn.Module:
        field_config = NeRFFieldConfig(**values["field"])

        def make_field() -> nn.Module:
            field = NeRFField(field_config, aabb)
            if deformed:
                field = DeformedField(field, DeformationField(DeformationConfig(**values["deformation"]), aabb))
            return field

        fine = make_field() if values["num_fine"] > 0 else None
        return HierarchicalRenderer(make_field(), fine, values["num_coarse"], values["num_fine"])

    return build


def _occupancy(deformed: bool) -> Callable[[dict, Tensor], nn.Module]:
    """The CPU path: a plane field (optionally seen through a grid deformation) marched through an occupancy grid."""
    def build(values: dict, aabb: Tensor) -> nn.Module:
        field = FastField(_fast_config(values["field"]), aabb)
        if deformed:
            deformation = values["deformation"]
            field = DeformedField(field, GridDeformation(GridDeformationConfig(
                **{**deformation, "resolutions": tuple(deformation["resolutions"])}), aabb))
        return OccupancyRenderer(field, _grid(values, aabb), **_occupancy_settings(values))

    return build


def _fast_config(values: dict) -> FastFieldConfig:
    """A field's config from preset or saved values (JSON keeps tuples as lists)."""
    time = values.get("time_resolution")
    return FastFieldConfig(**{**values, "resolutions": tuple(values["resolutions"]),
                              "time_resolution": time if time is None or isinstance(time, int) else tuple(time)})


def _grid(values: dict, aabb: Tensor) -> OccupancyGrid:
    """Cells beyond the box are empty at once; one grid per stretch of time for a dynamic field (each taking
    the union while the bins hold more than ``time_bins_merge`` of its cells, OccupancyGrid's merge_share)."""
    return OccupancyGrid(enclosing_cube(aabb), values["grid_resolution"], time_bins=values["time_bins"],
                         merge_share=values.get("time_bins_merge"))


def _occupancy_settings(values: dict) -> dict:
    """An occupancy renderer's settings from a preset (occupancy=False, an ablation: the grid is never probed,
    so every cell stays occupied)."""
    return dict(steps_per_cell=values["steps_per_cell"],
                update_every=values["update_every"] if values["occupancy"] else 0,
                probe_fraction=values["probe_fraction"],
                loss=LossConfig(regularizers={"tv": values["tv_weight"],
                                              "time_smoothness": values.get("time_smoothness_weight", 0.0),
                                              "time_staticness": values.get("time_staticness_weight", 0.0),
                                              "time_tv": values.get("time_tv_weight", 0.0)},
                                distortion=values.get("distortion_weight", 0.0)),
                early_stop=values["early_stop"], skip_factor=values["skip_factor"],
                train_min_weight=values.get("train_min_weight", 0.0), exposure_cells=values.get("exposure_cells", 0),
                render_steps_per_cell=values.get("render_steps_per_cell"))


# DecompositionLoss fields whose preset key has another name (the weights end in _weight there)
LOSS_WEIGHT_KEYS = {"entropy": "entropy_weight", "dynamic_area": "dynamic_area_weight",
                    "persistence": "persistence_weight", "mask_entropy": "mask_entropy_weight", "veil": "veil_weight"}


def _decomposition_loss(values: dict, shadow: bool) -> DecompositionLoss:
    """The decomposition's loss weights from its resolved settings: each DecompositionLoss field from the preset
    key of the same name (LOSS_WEIGHT_KEYS where renamed), the dataclass default where a run's saved settings
    predate it; the shadow penalty only with the shadow field (the preset's ``shadow`` is the field's switch)."""
    names = {f.name: LOSS_WEIGHT_KEYS.get(f.name, f.name) for f in fields(DecompositionLoss) if f.name != "shadow"}
    return DecompositionLoss(**{name: values[key] for name, key in names.items() if key in values},
                             shadow=values["shadow_weight"] if shadow else 0.0)


def _decomposition(values: dict, aabb: Tensor) -> nn.Module:
    """D²NeRF's two fields (static fast planes + a space-time plane field, or with ``dynamic_deformation`` a
    canonical plane field seen through a grid deformation, fastdef's) through one occupancy grid."""
    for part in ("field", "dynamic"):
        if values[part].get("color_leak", 0.0) > 0:
            raise InputError(f"decomp's {part} needs colours in [0, 1] (color_leak 0): in an additive blend a colour "
                             f"below 0 subtracts the other field's light")
    static = FastField(_fast_config(values["field"]), aabb)
    shadow = bool(values["shadow"])
    deformation, track = values.get("dynamic_deformation"), values.get("dynamic_track")
    if (deformation or track) and shadow:
        raise InputError("decomp's shadow needs the space-time dynamic field; with dynamic_deformation or "
                         "dynamic_track set, turn the shadow off")
    if deformation and track:
        raise InputError("decomp's dynamic field takes one of dynamic_deformation and dynamic_track, not both")
    if deformation:  # fastdef as the dynamic field: one canonical object, its motion in a grid deformation
        canonical = FastField(_fast_config({**values["dynamic"], "time_resolution": None}), aabb)
        dynamic = DeformedField(canonical, GridDeformation(GridDeformationConfig(
            **{**deformation, "resolutions": tuple(deformation["resolutions"])}), aabb))
    elif track:  # the dynamic field (its time planes, if any, for what the path does not explain) moved rigidly
        dynamic = DeformedField(FastField(_fast_config(values["dynamic"]), aabb), TrackDeformation(int(track)))
    else:
        dynamic = FastField(_fast_config({**values["dynamic"], "aux_outputs": int(shadow)}), aabb)
    if values.get("dynamic_shares_space"):  # the dynamic field's space planes are the static field's
        if deformation or track:
            raise InputError("decomp's dynamic_shares_space needs the space-time dynamic field; with "
                             "dynamic_deformation or dynamic_track set, turn it off")
        dynamic.share_space_planes(static)
    loss = _decomposition_loss(values, shadow)
    # the dynamic field's own grid, half the renderer's resolution (a probe of every cell costs an eighth), its
    # cells dilated by one: what moves is looked up with a margin around where it was seen; with
    # dynamic_threshold, a cell is empty below that opacity a step (else the renderer's grid's rule);
    # dynamic_time_bins: one grid per stretch of the clip, so that at a time the dynamic field is looked up only
    # near where it was in that stretch (1: the union over the clip)
    threshold = values.get("dynamic_threshold")
    dynamic_grid = OccupancyGrid(enclosing_cube(aabb), max(8, values["grid_resolution"] // 2), dilate=True,
                                 time_bins=values.get("dynamic_time_bins", 1),
                                 **({} if threshold is None else dict(threshold=threshold, absolute=True))) \
        if values.get("dynamic_occupancy") else None
    field = DecomposedField(static, dynamic, shadow, persistence=values["persistence_weight"] > 0,
                            dynamic_grid=dynamic_grid)
    return DecompositionRenderer(field, _grid(values, aabb), loss,
                                 **_occupancy_settings(values))


MODELS: dict[str, ModelSpec] = {spec.name: spec for spec in (
    ModelSpec("fast", "static, the CPU default: tri-plane features + occupancy grid", FastFieldConfig, PRESETS["fast"],
              "default", _occupancy(deformed=False)),
    ModelSpec("nerf", "static: vanilla NeRF (8x256 MLP, hierarchical sampling)", NeRFFieldConfig, PRESETS["nerf"],
              "paper", _hierarchical(deformed=False)),
    ModelSpec("fastdyn", "dynamic: fast + K-Planes' space-time planes", FastFieldConfig, PRESETS["fastdyn"],
              "default", _occupancy(deformed=False), dynamic=True),
    ModelSpec("fastdef", "dynamic: fast seen through a grid deformation", FastFieldConfig, PRESETS["fastdef"],
              "default", _occupancy(deformed=True), dynamic=True, has_deformation=True),
    ModelSpec("tnerf", "dynamic: NeRF with time input", NeRFFieldConfig, PRESETS["tnerf"], "paper",
              _hierarchical(deformed=False), dynamic=True),
    ModelSpec("dnerf", "dynamic: D-NeRF (canonical NeRF + deformation MLP)", NeRFFieldConfig, PRESETS["dnerf"],
              "paper", _hierarchical(deformed=True), dynamic=True, has_deformation=True),
    ModelSpec("decomp", "dynamic: D2NeRF-style static + dynamic fields (layers full/static/dynamic, a mask)",
              FastFieldConfig, PRESETS["decomp"], "default", _decomposition, dynamic=True, layered=True),
)}


def model_spec(name: str) -> ModelSpec:
    if name not in MODELS:
        raise InputError(f"unknown model {name!r}; choose one of: {', '.join(MODELS)}")
    return MODELS[name]


def dynamic_models() -> tuple[str, ...]:
    return tuple(name for name, spec in MODELS.items() if spec.dynamic)


def deformation_models() -> tuple[str, ...]:
    return tuple(name for name, spec in MODELS.items() if spec.has_deformation)


def help_text() -> str:
    """``--model`` help: each registered model with its summary and presets."""
    def presets(spec: ModelSpec) -> str:
        return ", ".join(f"{name} (default)" if name == spec.default_preset else name for name in spec.presets)

    return "; ".join(f"{spec.name} ({spec.summary}; presets {presets(spec)})" for spec in MODELS.values())


# Sampler settings added after runs were saved without them whose preset value changes the model's parts (its
# state dict): a saved run that lacks one was trained without the part, so it gets this value, not the preset's.
BEFORE_THEY_EXISTED = {"dynamic_occupancy": False, "exposure_cells": 0, "dynamic_shares_space": False}


@dataclass(frozen=True)
class ModelConfig:
    name: str = "nerf"
    preset: str | None = None  # None: the model's default preset
    overrides: dict = field(default_factory=dict)  # values that replace the preset's (field or sampler keys)
    # A trained run's settings as its config.json recorded them (``resolved()`` of the config it was trained
    # with): set, they are the model's, whatever the preset says today, so a later preset change cannot alter
    # the model an old checkpoint is loaded into. None: the preset with the overrides.
    saved: dict | None = None

    @property
    def spec(self) -> ModelSpec:
        return model_spec(self.name)

    @property
    def preset_name(self) -> str:
        return self.preset or (MODELS[self.name].default_preset if self.name in MODELS else "")

    def resolved(self) -> dict:
        return self._preset_values() if self.saved is None else self._saved_values()

    def _saved_values(self) -> dict:
        """The saved settings. A field setting the run does not record takes the field's default (a setting added
        later defaults to the behaviour before it); a sampler or training setting it lacks, the preset's, or for
        one that adds a part to the model (BEFORE_THEY_EXISTED), the value it had before it existed."""
        preset = self._preset_values(without_overrides=True)  # raises for an unknown model or preset
        saved_field = dict(self.saved.get("field", {}))
        unknown = sorted(set(saved_field) - {f.name for f in fields(self.spec.field_config)})
        if unknown:
            raise InputError(f"the run's config.json names {self.name} field settings this version does not know "
                             f"({', '.join(unknown)}); train it again with this version")
        earlier = {key: value for key, value in BEFORE_THEY_EXISTED.items() if key in preset}
        return {**preset, **earlier, **deepcopy(self.saved), "field": deepcopy(saved_field)}

    def _preset_values(self, without_overrides: bool = False) -> dict:
        spec = self.spec
        preset = self.preset_name
        if preset not in spec.presets:
            raise InputError(f"unknown preset {preset!r} for {self.name}; choose one of: {', '.join(spec.presets)}")
        values = {**spec.presets[preset], "field": {**spec.presets[preset]["field"]}}
        field_keys = {f.name for f in fields(spec.field_config)}
        for key, value in ({} if without_overrides else self.overrides).items():
            if key in field_keys:
                values["field"][key] = value
            elif key in values:
                values[key] = value
            else:
                raise InputError(f"{self.name} has no setting {key!r}")
        return values


def build_model(config: ModelConfig, aabb: Tensor) -> nn.Module:
    return config.spec.build(config.resolved(), aabb)


def describe(config: ModelConfig) -> dict:
    """What a run's config.json records of its model; ``resolved`` is read back as ``ModelConfig.saved``."""
    return {**{k: v for k, v in asdict(config).items() if k != "saved"}, "resolved": config.resolved()}
