"""``vidnerf study-static``: the static NeRF ablations of the brief's task 2 (the runs; the report is
:mod:`studies.static_nerf.report`).

Each ablation is a normal ``vidnerf train`` run folder under ``OUT/runs/<name>/`` trained for the same wall-clock
budget at a lower resolution, reused when it already exists with the same config (an interrupted study resumes),
then evaluated on the test split.
"""

from __future__ import annotations

import json
from pathlib import Path

from geometry.errors import InputError
from pipeline.evaluate import evaluate
from pipeline.train import TrainConfig, train
from pipeline.train_config import recorded_settings
from studies.static_nerf.ablations import ABLATIONS, Ablation
from studies.static_nerf.report import write_report


def _config(ablation: Ablation, data: Path, minutes: dict[str, float], downscale: int) -> TrainConfig:
    return TrainConfig(data=str(data), model=ablation.model, preset=ablation.preset, steps=10**7,
                       max_minutes=minutes[ablation.model],
                       downscale=downscale, seed=0, model_overrides=dict(ablation.model_overrides),
                       **ablation.train_overrides).with_preset_defaults()


def _existing(run: Path, config: TrainConfig) -> bool:
    """The run was trained with this config (a setting its config.json lacks, added since, counts as the same)
    and evaluated."""
    try:
        saved = json.loads((run / "config.json").read_text())["train"]
        wanted = json.loads(json.dumps(recorded_settings(config)))
        return all(saved.get(k, v) == v for k, v in wanted.items()) and (run / "eval" / "test" / "metrics.json").exists()
    except (OSError, json.JSONDecodeError, KeyError, AttributeError):
        return False


def run_study(data: Path, out: Path, minutes: dict[str, float], downscale: int, every: int,
              only: list[str] | None = None, show_progress: bool = True) -> str:
    """``minutes``: training budget per model name (``{"nerf": 5, "fast": 2}``)."""
    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    if downscale < 1:
        raise InputError(f"--downscale must be a whole number >= 1, got {downscale}")
    bad = {k: v for k, v in minutes.items() if not v > 0}
    if bad:
        raise InputError(f"training budgets must be positive minutes, got {bad}")
    names = {a.name for a in ABLATIONS}
    unknown = set(only or ()) - names
    if unknown:
        raise InputError(f"unknown ablation(s) {sorted(unknown)}; choose from {sorted(names)}")
    for ablation in ABLATIONS:
        if only and ablation.name not in only:
            continue
        run = Path(out) / "runs" / ablation.name
        config = _config(ablation, data, minutes, downscale)
        if _existing(run, config):
            continue
        train(config, run, overwrite=True, show_progress=show_progress)
        evaluate(run, "test", every=every, show_progress=show_progress)
    missing = [a.name for a in ABLATIONS if not (Path(out) / "runs" / a.name / "eval" / "test" / "metrics.json").exists()]
    if missing:  # --only trained a subset: the report compares them all, so it waits for the rest
        return (f"trained {', '.join(only or [])} into {Path(out) / 'runs'}; the report needs every ablation, "
                f"still missing: {', '.join(missing)} (run study-static without --only to train them)")
    return f"wrote {write_report(Path(out))}"
