"""Benchmark: what an occupancy grid of twice the resolution would save a dynamic run's training march ->
bench/results/fine_grid_<scene>.json.

A training march samples every occupied 64^3 cell of a time bin as a whole, though a cell is occupied where a corner
of it holds content (the render's refined grid, ``OccupancyGrid.refined``, cut a jumpingjacks view's marched samples
from 531k to 167k). This loads a run's checkpoint (``--resume``; only read), splits each occupied cell of each of
its grid's time bins in eight (``OccupancyGrid.refined`` at each of ``--times`` stratified times within the bin: a
half-size cell kept where a centre probe gives one step an opacity above the renderer's ``early_stop``, or where one
of its 26 neighbours does, within the coarse bin; the bin takes the union over its times), and marches one training
batch (the run's own ray draw at its last step) through the run's grid and through the fine one: samples marched,
samples kept (weight above the run's ``train_min_weight``), PSNR without jitter, and what building the fine grid
cost (probes and seconds).

    .venv/bin/python bench/fine_grid.py --resume runs/bench_dynamic/fastdyn_bouncingballs_ch32-s41
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.time_bins import batch_of, loaded_run, scored, write_record  # noqa: E402
from models.occupancy import OccupancyGrid  # noqa: E402


@torch.no_grad()
def fine_binned(grid: OccupancyGrid, density_fn, step_size: float, threshold: float, times: int
                ) -> tuple[OccupancyGrid, int]:
    """A grid of twice ``grid``'s resolution with its time bins: each bin the union of ``grid.refined`` at
    ``times`` stratified times in the bin (the render's refinement, once per time), its probe densities their
    maximum; and the number of probes it took."""
    bins, resolution = grid.time_bins, 2 * grid.resolution
    occupied = torch.zeros((bins,) + (resolution,) * 3, dtype=torch.bool)
    density = torch.zeros(occupied.shape)
    probes = 8 * times * int(grid.occupied.sum())  # refined probes every half-size cell of the bin's cells
    for b in range(bins):
        for k in range(times):
            fine = grid.refined(density_fn, step_size, threshold, (b + (k + 0.5) / times) / bins)
            occupied[b] |= fine.occupied[0]
            density[b] = torch.maximum(density[b], fine.density[0])
    out = OccupancyGrid(grid.aabb, resolution, grid.decay, threshold, absolute=True, time_bins=bins)
    out.occupied, out.density = occupied, density
    out.occupied_aabb = grid.occupied_aabb.clone()
    return out, probes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resume", type=Path, required=True, metavar="RUN")
    parser.add_argument("--times", type=int, nargs="+", default=[1, 2, 4], help="probe times per bin to try")
    parser.add_argument("--rays", type=int, default=32768)
    args = parser.parse_args()
    start = time.perf_counter()
    config, dataset, state = loaded_run(args.resume)
    model, coarse = state.model, state.model.grid
    rays, target, background = batch_of(state, config, dataset, args.rays)
    results = {"the run's grid": scored(model, rays, target, background, coarse)}
    for times in args.times:
        began = time.perf_counter()
        fine, probes = fine_binned(coarse, model.field.density, model.step_size, model.early_stop, times)
        built = time.perf_counter() - began
        results[f"twice the resolution, {times} probe times a bin"] = {
            **scored(model, rays, target, background, fine), "probes": probes, "build_seconds": round(built, 2)}
    write_record("fine_grid", config, {"run": str(args.resume), "step": state.step, "bins": coarse.time_bins,
                                       "resolution": coarse.resolution, "rays": int(rays.shape[0]), "grids": results},
                 start)


if __name__ == "__main__":
    main()
