"""An occupancy grid that lets a renderer skip empty space (the idea of nerfacc's ``OccGridEstimator``,
written in plain PyTorch so it runs on a CPU).

The scene box is split into ``resolution^3`` cells. Every few training steps a share of the cells is probed:
one random point per cell is sent through the field's density, and an exponential moving average
(``decay``) of those densities is kept. A cell is occupied while its opacity over one marching step,
``1 - exp(-density * step)``, exceeds ``min(threshold, mean)``; the mean keeps the grid from emptying early in
training, when every density is small. Rays then march in equal steps through the box and only samples in
occupied cells are evaluated.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def enclosing_cube(aabb: Tensor) -> Tensor:
    """The cube ``[2, 3]`` centred on ``aabb [2, 3]`` whose side is the box's longest: a grid over it has cubic
    cells, so a flat scene (a table top, a ground plane) does not force steps as short as its thinnest side."""
    centre, half = aabb.mean(dim=0), (aabb[1] - aabb[0]).max() / 2
    return torch.stack([centre - half, centre + half])


class OccupancyGrid(nn.Module):
    def __init__(self, aabb: Tensor, resolution: int = 64, decay: float = 0.95, threshold: float = 0.01,
                 dilate: bool = False):
        """``dilate``: also mark the 26 neighbours of occupied cells, so rays that graze a cell's thin sliver of
        content (which random probes may miss) are still sampled; exact rims for about twice the samples."""
        super().__init__()
        self.resolution, self.decay, self.threshold, self.dilate = resolution, decay, threshold, dilate
        self.register_buffer("aabb", aabb.clone().float())
        # EMA of probed densities; -1 marks a cell never probed, which counts as occupied
        self.register_buffer("density", torch.full((resolution,) * 3, -1.0))
        self.register_buffer("occupied", torch.ones((resolution,) * 3, dtype=torch.bool))  # all, until probed
        self.register_buffer("occupied_aabb", aabb.clone().float())  # the box around the occupied cells

    @property
    def cell_size(self) -> Tensor:  # [3]
        return (self.aabb[1] - self.aabb[0]) / self.resolution

    def cell_index(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """Integer cell coordinates ``[..., 3]`` of world ``positions [..., 3]`` and whether they are inside."""
        normalized = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        inside = ((normalized >= 0) & (normalized < 1)).all(dim=-1)
        index = (normalized * self.resolution).long().clamp(0, self.resolution - 1)
        return index, inside

    def query(self, positions: Tensor) -> Tensor:
        """Boolean ``[...]``: the point is inside the box and its cell is occupied."""
        index, inside = self.cell_index(positions)
        return inside & self.occupied[index[..., 0], index[..., 1], index[..., 2]]

    @torch.no_grad()
    def update(self, density_fn, step_size: float, fraction: float = 1.0, chunk: int = 65536) -> None:
        """Probe ``fraction`` of the cells with ``density_fn(points [N, 3]) -> [N]`` and refresh occupancy."""
        cells = self.resolution**3
        count = max(1, int(cells * fraction))
        flat = torch.randperm(cells, device=self.density.device)[:count] if count < cells else \
            torch.arange(cells, device=self.density.device)
        r = self.resolution
        index = torch.stack([flat // (r * r), (flat // r) % r, flat % r], dim=-1)
        points = self.aabb[0] + (index + torch.rand_like(index, dtype=torch.float32)) * self.cell_size
        probed = torch.cat([density_fn(points[i:i + chunk]).float() for i in range(0, count, chunk)])
        current = self.density.view(-1)
        old = current[flat]
        current[flat] = torch.where(old < 0, probed, (old * self.decay).maximum(probed))
        known = self.density >= 0
        alpha = 1 - torch.exp(-self.density.clamp(min=0) * step_size)
        occupied = ~known | (alpha > min(self.threshold, float(alpha[known].mean())))
        if self.dilate:
            occupied = torch.nn.functional.max_pool3d(occupied[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
        self.occupied = occupied
        self.occupied_aabb = self.bounds(occupied)

    def bounds(self, occupied: Tensor) -> Tensor:
        """``[2, 3]`` box around the ``occupied`` cells (a zero-size box at the centre when none is)."""
        cells = occupied.nonzero()
        if cells.shape[0] == 0:
            centre = self.aabb.mean(dim=0)
            return torch.stack([centre, centre])
        return self.aabb[0] + torch.stack([cells.amin(dim=0), cells.amax(dim=0) + 1]).float() * self.cell_size

    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())
