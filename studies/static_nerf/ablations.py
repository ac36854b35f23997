"""The static NeRF study's ablations: each one ``vidnerf train`` run changing one thing against its baseline."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Ablation:
    name: str
    model: str
    question: str
    preset: str | None = None
    model_overrides: dict = field(default_factory=dict)
    train_overrides: dict = field(default_factory=dict)


NERF_BASE = "nerf-tiny"
FAST_BASE = "fast"
# The ablations run at a quarter of lego's resolution (100x100) on one core. `nerf` ablates around its `tiny`
# preset with 512-ray batches: `small` manages only about 100 steps of 1,024 rays in 5 minutes on one core,
# too early in training for any comparison to mean something. fast's finest plane is scaled with the
# resolution (128 cells, about a pixel's footprint) so its baseline is the model as it should be set up there.
NERF_BATCH = {"batch_rays": 512}
FAST_PLANES = {"resolutions": (16, 32, 64, 128)}
ABLATIONS = (
    Ablation(NERF_BASE, "nerf", "baseline: 4x64, skip at 2, PE L = 10 / 4, 32 coarse + 32 fine samples", "tiny",
             {}, NERF_BATCH),
    Ablation("nerf-no-pe", "nerf", "positional encoding off (raw x, d)", "tiny",
             {"position_frequencies": 0, "direction_frequencies": 0}, NERF_BATCH),
    Ablation("nerf-L5", "nerf", "PE with L = 5 on positions", "tiny", {"position_frequencies": 5}, NERF_BATCH),
    # ReLU density (the paper's) can die at the start (zero density everywhere has zero gradient); the same
    # encoding comparison with softplus density, which cannot:
    Ablation("nerf-tiny-softplus", "nerf", "baseline with softplus density", "tiny",
             {"density_activation": "softplus"}, NERF_BATCH),
    Ablation("nerf-no-pe-softplus", "nerf", "softplus density, positional encoding off", "tiny",
             {"density_activation": "softplus", "position_frequencies": 0, "direction_frequencies": 0}, NERF_BATCH),
    Ablation("nerf-L5-softplus", "nerf", "softplus density, PE with L = 5", "tiny",
             {"density_activation": "softplus", "position_frequencies": 5}, NERF_BATCH),
    Ablation("nerf-no-hierarchical", "nerf", "one pass of 64 stratified samples (same count, no fine pass)",
             "tiny", {"num_coarse": 64, "num_fine": 0}, NERF_BATCH),
    Ablation("nerf-half-samples", "nerf", "half the samples: 16 coarse + 16 fine", "tiny",
             {"num_coarse": 16, "num_fine": 16}, NERF_BATCH),
    Ablation("nerf-6x128", "nerf", "wider and deeper: 6x128, skip at 3", "tiny", {"width": 128, "depth": 6, "skip": 3},
             NERF_BATCH),
    Ablation("nerf-constant-lr", "nerf", "constant learning rate (no decay)", "tiny", {},
             {**NERF_BATCH, "lr": 1e-3, "lr_final": 1e-3}),
    Ablation(FAST_BASE, "fast", "baseline: tri-planes (16-128) + occupancy grid + early ray termination", "default",
             FAST_PLANES),
    Ablation("fast-no-occupancy", "fast", "occupancy grid off (every cell sampled)", "default",
             {**FAST_PLANES, "occupancy": False}),
    Ablation("fast-no-early-stop", "fast", "early ray termination off", "default", {**FAST_PLANES, "early_stop": 0.0}),
    Ablation("fast-constant-lr", "fast", "constant learning rate (no decay)", "default", FAST_PLANES,
             {"lr": 2e-2, "lr_final": 2e-2}),
)
