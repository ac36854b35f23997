"""Benchmark: what an occupancy grid of twice the resolution would save a dynamic run's training march ->
bench/results/fine_grid_<scene>.json.

A training march samples every occupied 64^3 cell of a time bin as a whole, though a cell is occupied where a corner
of it holds content (the render's refined grid, ``OccupancyGrid.refined``, cut a jumpingjacks view's marched samples
from 531k to 167k). This loads a run's checkpoint (``--resume``; only read), splits each occupied cell of each of its
grid's time bins in eight, probes the field at every half-size cell's centre at ``--times`` stratified times within
the bin, keeps a half-size cell where a probe gives one step an opacity above the renderer's ``early_stop`` (or where
one of its 26 neighbours does, within the coarse bin), and marches one training batch (the run's own ray draw at its
last step) through the run's grid and through the fine one: samples marched, samples kept (weight above the run's
``train_min_weight``), PSNR without jitter, and what building the fine grid cost (probes and seconds).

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
from models.occupancy import OccupancyGrid, dilated  # noqa: E402


@torch.no_grad()
def fine_binned(grid: OccupancyGrid, density_fn, step_size: float, threshold: float, times: int,
                chunk: int = 65536) -> tuple[OccupancyGrid, int]:
    """A grid of twice ``grid``'s resolution with its time bins, each bin's occupied cells split in eight and kept
    where a centre probe at one of ``times`` stratified times in the bin (or a neighbour's) is above ``threshold``;
    and the number of probes it took."""
    bins, resolution = grid.time_bins, 2 * grid.resolution
    occupied = torch.zeros((bins,) + (resolution,) * 3, dtype=torch.bool)
    density = torch.zeros(occupied.shape)
    corners = torch.stack(torch.meshgrid(*[torch.arange(2)] * 3, indexing="ij"), -1).reshape(1, 8, 3)
    probes = 0
    for b in range(bins):
        cells = grid.occupied[b].nonzero()  # [C, 3]
        fine = (cells[:, None, :] * 2 + corners).reshape(-1, 3)  # [8C, 3]
        points = grid.aabb[0] + (fine + 0.5) * (grid.cell_size / 2)
        peak = torch.zeros(fine.shape[0])
        for k in range(times):
            when = torch.full((1, 1), (b + (k + 0.5) / times) / bins)
            peak = torch.maximum(peak, torch.cat([density_fn(part, when.expand(part.shape[0], 1)).float()
                                                  for part in points.split(chunk)]))
            probes += points.shape[0]
        seen = torch.zeros((resolution,) * 3, dtype=torch.bool)
        kept = fine[1 - torch.exp(-peak * step_size) > threshold]
        seen[kept[:, 0], kept[:, 1], kept[:, 2]] = True
        within = grid.occupied[b].repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
        occupied[b] = dilated(seen[None])[0] & within
        density[b, fine[:, 0], fine[:, 1], fine[:, 2]] = peak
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
