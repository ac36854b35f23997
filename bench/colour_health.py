"""Diagnostic: has a trained ``fast``/``fastdyn`` run's colour died? -> bench/results/colour_health/<run>.json.

A run whose colour MLP drove its logits into the sigmoid's flat tail renders every surface black (or grey
over the background) and learns no more colour, while its densities stay fine; a hellwarrior run at 15 minutes
scored 22.3 dB that way, against 24.3 for one that kept its colours. This samples the scene box at random
points (and times), keeps those with density above ``--min-density``, and records their colour spread and
their colour logits (percentiles, the share beyond +-LIVE_LOGIT, where the sigmoid has no gradient left).

    .venv/bin/python bench/colour_health.py runs/bench_dynamic/fastdyn_hellwarrior
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.fast import LIVE_LOGIT, FastField, color_activation  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.loaded_run import load_run  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "colour_health"


def dense_points(field: FastField, count: int, min_density: float, generator: torch.Generator, dynamic: bool
                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Uniform points ``[M, 3]`` in the field's box (and times ``[M, 1]``) where its density exceeds
    ``min_density``."""
    low, high = field.aabb[0], field.aabb[1]
    points = low + (high - low) * torch.rand(count, 3, generator=generator)
    times = torch.rand(count, 1, generator=generator) if dynamic else None
    keep = field.density(points, times) > min_density
    return points[keep], None if times is None else times[keep]


def colour_health(run: Path, count: int = 200_000, min_density: float = 1.0, seed: int = 0) -> dict:
    loaded = load_run(run, "cpu")
    field = getattr(loaded.model, "field", None)
    if not isinstance(field, FastField):
        raise SystemExit(f"error: {run} is a {loaded.config.model} run; this looks inside fast/fastdyn fields only")
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        points, times = dense_points(field, count, min_density, generator, field.time_planes is not None)
        if points.shape[0] == 0:
            raise SystemExit(f"error: no point of {run} has density above {min_density}; lower --min-density")
        directions = torch.nn.functional.normalize(torch.randn(points.shape[0], 3, generator=generator), dim=-1)
        _, raw = field.logits(points, directions, times)
        rgb = color_activation(raw, field.config.color_padding, field.config.color_leak)
    quantiles = torch.tensor([0.01, 0.5, 0.99], dtype=raw.dtype)
    return {
        # the run folder as bench/dynamic.py records it
        "run": os.path.relpath(Path(run).resolve(), ROOT), "step": loaded.step,
        "dense_points": int(points.shape[0]), "min_density": min_density,
        "field": {"color_padding": field.config.color_padding, "color_leak": field.config.color_leak},
        "rgb_mean": rgb.mean(0).tolist(), "rgb_std": rgb.std(0).tolist(),
        "logit_quantiles_1_50_99": torch.quantile(raw.flatten(), quantiles).tolist(),
        "share_beyond_live_range": float((raw.abs() > LIVE_LOGIT).float().mean()), "live_logit": LIVE_LOGIT,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--min-density", type=float, default=1.0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # small, and it may run beside a benchmark's evaluation
    for run in args.runs:
        record = colour_health(run, args.points, args.min_density)
        atomic_write_json(RESULTS / f"{run.name}.json", record)
        print(f"{run.name}: {record['dense_points']} dense points, rgb std {[round(v, 4) for v in record['rgb_std']]}, "
              f"logits 1/50/99 % {[round(v, 1) for v in record['logit_quantiles_1_50_99']]}, "
              f"{record['share_beyond_live_range']:.1%} beyond +-{LIVE_LOGIT:g}")


if __name__ == "__main__":
    main()
