"""Benchmark: what a time-binned occupancy grid keeps of a trained dynamic run -> bench/results/time_bins_<scene>.json.

A dynamic run trains through one grid, the union over the clip: where anything is at any time. A grid per stretch
of the clip (``OccupancyGrid(time_bins=B)``) marches fewer samples, but each bin sees its content through fewer
probes (one random point and time per cell and refresh). This loads a run's checkpoint (``--resume``; only read),
probes a ``B``-bin grid from its field ``--refreshes`` times as training would, and renders one training batch
(the run's own ray draw at its last step, no jitter) through the run's own grid, through the bins, and through the
bins each dilated by a cell within their union (``dilate_bins``, the default): PSNR against the batch's pixels,
samples marched (a training march) and samples kept (weight above the run's ``train_min_weight``).

    .venv/bin/python bench/time_bins.py --resume runs/bench_dynamic/fastdyn_jumpingjacks_val-s37-base --bins 8
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models.occupancy import OccupancyGrid  # noqa: E402
from pipeline.distributed import TrainSync  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.run import load_checkpoint  # noqa: E402
from pipeline.train_config import read_run_config, run_dataset  # noqa: E402
from pipeline.train_loop import init_state, training_batch  # noqa: E402


@torch.no_grad()
def scored(model, rays, target, background, grid: OccupancyGrid) -> dict:
    """The batch through ``grid``: PSNR, samples a training march takes, samples the render keeps."""
    out = model(rays, randomized=False, background=background, grid=grid)
    mse = float(((out.rgb - target) ** 2).mean())
    torch.manual_seed(0)  # the same march jitter for every grid
    marched = model.march(rays, randomized=True, grid=grid, step=model.step_size)[0].numel()
    return {"psnr": round(-10 * math.log10(mse), 3), "marched_samples": marched,
            "kept_samples": int(out.samples_per_ray.sum()), "occupied_fraction": round(grid.occupied_fraction(), 4)}


def loaded_run(run: Path) -> tuple:
    """A run's config, dataset and training state from its checkpoint (the run is only read), on the CPU."""
    config = read_run_config(run)
    dataset = run_dataset(config)
    device = torch.device("cpu")
    return config, dataset, init_state(config, dataset, device, load_checkpoint(run, device), run)


def batch_of(state, config, dataset, rays: int) -> tuple:
    """``rays`` training rays, their pixels and background: the run's own draw at its last step."""
    state.batch_rays = rays
    return training_batch(state, config, dataset, TrainSync())[:3]


def write_record(name: str, config, record: dict, start: float) -> None:
    """``record`` with the CPU, torch and the wall time -> bench/results/<name>_<scene>.json; its grids printed."""
    record = {"cpu": cpu_record(), **record, "torch": torch.__version__, "threads": torch.get_num_threads(),
              "wall_seconds": round(time.perf_counter() - start, 1)}
    atomic_write_json(ROOT / "bench" / "results" / f"{name}_{Path(config.data).name}.json", record)
    print(json.dumps(record["grids"], indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resume", type=Path, required=True, metavar="RUN")
    parser.add_argument("--bins", type=int, default=8)
    parser.add_argument("--refreshes", type=int, default=40)
    parser.add_argument("--rays", type=int, default=32768)
    args = parser.parse_args()
    start = time.perf_counter()
    config, dataset, state = loaded_run(args.resume)
    model, union = state.model, state.model.grid
    binned = OccupancyGrid(union.aabb, union.resolution, union.decay, union.threshold, union.dilate,
                           time_bins=args.bins)
    torch.manual_seed(0)
    for _ in range(args.refreshes):
        binned.update(model.field.density, model.step_size, model.probe_fraction)
    rays, target, background = batch_of(state, config, dataset, args.rays)
    results = {"union (the run's grid)": scored(model, rays, target, background, union)}
    for dilate in (False, True):
        binned.dilate_bins = dilate
        binned.refresh_occupancy(model.step_size)
        name = "bins dilated within their union" if dilate else "bins"
        results[name] = scored(model, rays, target, background, binned)
    write_record("time_bins", config, {"run": str(args.resume), "step": state.step, "bins": args.bins,
                                       "refreshes": args.refreshes, "rays": int(rays.shape[0]), "grids": results}, start)


if __name__ == "__main__":
    main()
