"""The occupancy renderer's march (:meth:`models.occupancy_renderer.OccupancyRenderer.march`): where its rays go
(:class:`RayPath`) and the two steppers that walk them through the grid in rounds, returning each round's
samples in occupied cells: :class:`TensorSteps` in tensor operations (any device) and :class:`KernelSteps` in
the compiled kernel (:func:`models.fused.march`, CPU), which give the same samples."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from geometry import RayBundle
from models import fused
from models.occupancy import OccupancyGrid


class MarchSettings(Protocol):
    """What the steppers read of their renderer (``OccupancyRenderer``)."""
    segment: int  # steps a tensor round
    skip_factor: int  # the coarse grid's blocks, in cells a side (0: no skipping)
    skip_block: int  # steps passed over at once where the coarse grid is empty
    round_samples: int  # samples a ray keeps a kernel round


@dataclass(frozen=True)
class MarchValues:
    """:class:`MarchSettings` as plain values (a renderer's own, changed for another grid)."""
    segment: int
    skip_factor: int
    skip_block: int
    round_samples: int


@dataclass
class Reordered:
    """The rows of ``source [M, F]`` taken in the order ``order [M]``, gathered when selected: ``rows[keep]``
    is ``source[order][keep]`` in one copy (a render keeps about half of its density pass's features)."""
    source: Tensor
    order: Tensor

    def __getitem__(self, keep: Tensor) -> Tensor:
        return self.source[self.order[keep]]


@dataclass
class Stopping:
    """Where a kernel round may end early: each ray's optical depth so far ``depth [R]`` (the renderer's,
    updated in place after every round), the depth at which a ray stops (``stop_depth``), the world length of a
    step (``step_size``) and the samples kept past a predicted stop (``slack``)."""
    depth: Tensor
    stop_depth: float
    step_size: float
    slack: int


@dataclass
class RayPath:
    """Where the rays of a march go: step ``s`` of ray ``r`` is at ``t_enter[r] + (s + offset[r]) * dt[r]``
    (all ``[R]``), while ``s < total`` and ``t < t_exit[r]``."""
    rays: RayBundle
    t_enter: Tensor
    t_exit: Tensor
    dt: Tensor
    offset: Tensor
    total: int

    def entering(self) -> Tensor:
        """The rays ``[A]`` (indices) whose interval holds any length to march."""
        return ((self.t_exit - self.t_enter) / self.dt > 0).nonzero()[:, 0]


class TensorSteps:
    """The march in tensor operations (any device): ``segment`` steps of every marching ray a round, the
    occupancy looked up for all of them at once, except blocks of steps that the coarse grid shows far from any
    occupied cell."""

    def __init__(self, path: RayPath, grid: OccupancyGrid, settings: "MarchSettings",
                 stopping: Stopping | None = None):
        """``stopping`` is not read: a round marches ``segment`` steps of every ray whatever their depth."""
        self.path, self.grid = path, grid
        self.segment, self.block, self.factor = settings.segment, settings.skip_block, settings.skip_factor
        self.alive = path.entering()
        self.start = 0

    def next(self) -> tuple[Tensor, Tensor, Tensor] | None:
        """The next round's samples in occupied cells: their rays ``[M]`` (ray by ray), ``t [M]``, points
        ``[M, 3]``; None when no ray marches."""
        path, alive, rays = self.path, self.alive, self.path.rays
        if alive.numel() == 0 or self.start >= path.total:
            return None
        t_enter, t_exit, dt, offset = path.t_enter, path.t_exit, path.dt, path.offset
        start, end, block = self.start, min(self.start + self.segment, path.total), self.block
        firsts = torch.arange(start, end, block, device=dt.device, dtype=dt.dtype)  # [B] first step of each
        if self.factor:
            times = None if rays.times is None else rays.times[alive, None]  # [A, 1, 1]
            middle = t_enter[alive, None] + (firsts + block / 2) * dt[alive, None]  # [A, B]
            centres = rays.origins[alive, None] + middle[..., None] * rays.directions[alive, None]
            near = self.grid.query_coarse(centres, times, self.factor)
        else:  # no skipping: every (ray, step) pair
            near = torch.ones(alive.shape[0], firsts.shape[0], dtype=torch.bool, device=dt.device)
        pair_rows, pair_blocks = near.nonzero(as_tuple=True)
        marching = alive[pair_rows]  # [P] the ray of each (ray, block) pair, in ray then block order
        steps = firsts[pair_blocks, None] + torch.arange(block, device=dt.device, dtype=dt.dtype)  # [P, block]
        t = t_enter[marching, None] + (steps + offset[marching, None]) * dt[marching, None]
        points = rays.origins[marching, None] + t[..., None] * rays.directions[marching, None]
        pair_times = None if rays.times is None else rays.times[marching, None]  # [P, 1, 1]
        active = (steps < end) & (t < t_exit[marching, None]) & self.grid.query(points, pair_times)
        self.alive = alive[t_enter[alive] + end * dt[alive] < t_exit[alive]]
        self.start = end
        return marching[active.nonzero()[:, 0]], t[active], points[active]

    def stop(self, stopped: Tensor) -> None:
        """No more steps for the rays where ``stopped [R]`` is true."""
        self.alive = self.alive[~stopped[self.alive]]


class KernelSteps:
    """The march in the compiled kernel (:func:`models.fused.march`, CPU): each marching ray steps on until it
    has ``round_samples`` samples in occupied cells (or leaves), one loop per ray, passing over the blocks of
    steps the coarse grid shows far from any occupied cell as :class:`TensorSteps` does.

    With ``stopping``, a ray's round also ends ``stopping.slack`` samples after the one where the grid's cell
    densities (``OccupancyGrid.density``) predict that the ray stops: without it a round goes on
    past an opaque surface to its 16th sample, samples the density pass evaluates and the ray's stop then drops
    (23 % of a lego render's, 43 % of a jumpingjacks one's, ``bench/march_shares.py``). The samples kept are a
    prefix of the same round's; a prediction that came too soon costs the ray another round."""

    def __init__(self, path: RayPath, grid: OccupancyGrid, settings: "MarchSettings",
                 stopping: Stopping | None = None):
        self.path, self.grid, self.budget = path, grid, settings.round_samples
        self.stopping = stopping
        self.factor, self.block = settings.skip_factor, settings.skip_block
        self.coarse = self.grid.coarse_occupied(self.factor) if self.factor else None
        self.alive = path.entering()
        self.bins = self.grid.time_bin(path.rays.times, path.t_enter.shape)  # [R]
        self.first = torch.zeros_like(self.alive)

    def next(self) -> tuple[Tensor, Tensor, Tensor] | None:
        path, alive = self.path, self.alive
        if alive.numel() == 0 or path.total == 0:
            return None
        stopping, predict = self.stopping, {}
        if stopping is not None:
            predict = dict(density=self.grid.density, depth=stopping.depth[alive], stop_depth=stopping.stop_depth,
                           step_size=stopping.step_size, slack=stopping.slack)
        rows, t, points, first, done = fused.march(
            path.rays.origins, path.rays.directions, path.t_enter, path.t_exit, path.dt, path.offset, alive,
            self.first, self.bins[alive], self.grid.occupied, self.grid.aabb, path.total, self.budget, self.coarse,
            self.factor, self.block, **predict)
        self.alive, self.first = alive[~done], first[~done]
        return rows, t, points

    def stop(self, stopped: Tensor) -> None:
        going = ~stopped[self.alive]
        self.alive, self.first = self.alive[going], self.first[going]
