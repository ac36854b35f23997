"""An occupancy grid that lets a renderer skip empty space (the idea of nerfacc's ``OccGridEstimator``,
written in plain PyTorch so it runs on a CPU).

The scene box is split into ``resolution^3`` cells. Every few training steps a share of the cells is probed:
one random point per cell is sent through the field's density, and an exponential moving average
(``decay``) of those densities is kept. A cell is occupied while its opacity over one marching step,
``1 - exp(-density * step)``, exceeds ``min(threshold, mean)``; the mean keeps the grid from emptying early in
training, when every density is small. Rays then march in equal steps through the box and only samples in
occupied cells are evaluated.

For dynamic fields the grid is time-aware: ``time_bins`` grids, one per stretch of [0, 1], each probed at
random times inside its stretch, so a ray at time t samples only where something is *at that time* (a
moving object's cells are empty in the bins it has left). ``time_bins = 1`` with a dynamic field keeps the
union over time. A refresh probes a cell occupied at any time in every bin (so each bin follows its content as
often as one union grid would), and every other cell in one bin drawn at random (so content appearing where
nothing was is still found): about the union grid's cost, not ``time_bins`` times it. Each bin's cells are
dilated by one cell within the union of the bins: one random point a refresh finds a thin or fast part in a
bin's stretch less often than in the whole clip. With ``merge_share``, every bin takes the union at a refresh
where the bins hold on average more than that share of the union's cells: bins that barely shrink the grid save
few samples (bouncingballs' bins hold 0.92 of their union and gave 1.01-1.04x the steps, jumpingjacks' 0.68 and
1.17x), and on the one scene of that kind screened they cost 0.77 dB on ``val`` (docs/experiments.md, session 39).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from geometry.errors import InputError


def dilated(occupied: Tensor) -> Tensor:
    """``occupied [..., X, Y, Z]`` (bool) or'ed with each cell's 26 neighbours (a 3x3x3 maximum filter, nothing
    beyond the borders), one axis at a time: the box filter is separable, and shifted or-ing of bools is cheap
    where ``max_pool3d`` of a float copy took 47 ms at 128^3 on a 2-core CPU."""
    out = occupied.clone()
    for dim in (-3, -2, -1):
        before, n = out.clone(), out.shape[dim]
        if n > 1:
            out.narrow(dim, 1, n - 1).logical_or_(before.narrow(dim, 0, n - 1))
            out.narrow(dim, 0, n - 1).logical_or_(before.narrow(dim, 1, n - 1))
    return out


def any_in_blocks(occupied: Tensor, factor: int) -> Tensor:
    """``occupied [T, X, X, X]`` (bool) -> ``[T, B, B, B]``, ``B = ceil(X / factor)``: whether any cell of each
    ``factor^3`` block is true (the last blocks hold what is left), as ``max_pool3d(..., ceil_mode=True)``."""
    bins, size = occupied.shape[0], occupied.shape[1]
    blocks = -(-size // factor)
    padded = occupied.new_zeros((bins,) + (blocks * factor,) * 3)
    padded[:, :size, :size, :size] = occupied
    return padded.view(bins, blocks, factor, blocks, factor, blocks, factor).any(6).any(4).any(2)


def bins_share(occupied: Tensor, union: Tensor) -> float:
    """The mean over bins of ``occupied [B, R, R, R]``'s occupied cells, as a share of ``union [R, R, R]``'s (1:
    every bin holds the whole union; 1 for an empty union)."""
    total = int(union.sum())
    return 1.0 if total == 0 else int(occupied.sum()) / (occupied.shape[0] * total)


class OccupancyGrid(nn.Module):
    def __init__(self, aabb: Tensor, resolution: int = 64, decay: float = 0.95, threshold: float = 0.01,
                 dilate: bool = False, time_bins: int = 1, absolute: bool = False, dilate_bins: bool = True,
                 merge_share: float | None = None):
        """``dilate``: also mark the 26 neighbours of occupied cells, so rays that graze a cell's thin sliver of
        content (which random probes may miss) are still sampled; exact rims for about twice the samples.
        ``absolute``: the threshold alone decides, never lowered to the mean: a grid that may empty, for a field
        that should be empty nearly everywhere (a decomposition's dynamic field). ``dilate_bins`` (with time bins):
        each bin's cells dilated by one within the union of the bins (see the module's notes). ``merge_share`` (with
        time bins; None: never): every bin takes the union where the bins hold on average more than this share of
        its cells (:func:`bins_share`), decided again at every refresh (see the module's notes)."""
        super().__init__()
        if merge_share is not None and not 0 < merge_share <= 1:  # the preset's time_bins_merge: one line, exit 2
            raise InputError(f"time_bins_merge must lie in (0, 1] (the bins' share of their union's cells above "
                             f"which they take it, OccupancyGrid's merge_share) or be null for never, got {merge_share}")
        self.resolution, self.decay, self.threshold, self.dilate = resolution, decay, threshold, dilate
        self.absolute, self.dilate_bins = absolute, dilate_bins
        self.time_bins, self.merge_share = time_bins, merge_share
        self.merged = False  # whether the last refresh gave every bin the union (merge_share)
        self.register_buffer("aabb", aabb.clone().float())
        # EMA of probed densities per time bin; -1 marks a cell never probed, which counts as occupied
        self.register_buffer("density", torch.full((time_bins,) + (resolution,) * 3, -1.0))
        self.register_buffer("occupied", torch.ones((time_bins,) + (resolution,) * 3, dtype=torch.bool))
        self.register_buffer("occupied_aabb", aabb.clone().float())  # the box around the occupied cells
        self._coarse: dict = {}  # coarse_occupied's blocks, by factor; emptied whenever occupancy changes

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """Runs saved before grids had a time axis stored ``density`` / ``occupied`` as ``[R, R, R]``. A grid of
        one bin (the union over time) loads into a time-binned one as every bin's occupancy, with its densities
        unknown: a superset of each bin's content until the next refresh probes every cell of every bin."""
        for name in ("density", "occupied"):
            key = prefix + name
            if key in state_dict and state_dict[key].ndim == 3:
                state_dict[key] = state_dict[key][None]
            if key in state_dict and state_dict[key].shape[0] == 1 and self.time_bins > 1:
                union = state_dict[key].expand(self.time_bins, *state_dict[key].shape[1:])
                state_dict[key] = union.clone() if name == "occupied" else torch.full_like(union, -1.0)
        self._coarse = {}
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def cell_size(self) -> Tensor:  # [3]
        return (self.aabb[1] - self.aabb[0]) / self.resolution

    def cell_index(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """Integer cell coordinates ``[..., 3]`` of world ``positions [..., 3]`` and whether they are inside."""
        normalized = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        inside = ((normalized >= 0) & (normalized < 1)).all(dim=-1)
        index = (normalized * self.resolution).long().clamp(0, self.resolution - 1)
        return index, inside

    def time_bin(self, times: Tensor | None, shape: torch.Size) -> Tensor:
        """Bin index ``shape`` of ``times [..., 1]`` (bin 0 for a static scene or a single bin)."""
        if times is None or self.time_bins == 1:
            return torch.zeros(shape, dtype=torch.long, device=self.occupied.device)
        return (times[..., 0] * self.time_bins).long().clamp(0, self.time_bins - 1).expand(shape)

    def query(self, positions: Tensor, times: Tensor | None = None) -> Tensor:
        """Boolean ``[...]``: the point is inside the box and its cell is occupied (at ``times [..., 1]``)."""
        index, inside = self.cell_index(positions)
        bins = self.time_bin(times, index.shape[:-1])
        return inside & self.occupied[bins, index[..., 0], index[..., 1], index[..., 2]]

    def coarse_occupied(self, factor: int) -> Tensor:
        """``[time_bins, B, B, B]`` with ``B = ceil(resolution / factor)``: blocks of ``factor^3`` cells, true
        where the block or one of its 26 neighbours holds an occupied cell. Where a point's block (clamped into
        the box) is false, every occupied cell is more than ``factor`` cells from the point's cell along some axis."""
        key = (factor, self.occupied.device)  # update() and loading empty the cache; a device move changes the key
        if key not in self._coarse:
            self._coarse = {key: dilated(any_in_blocks(self.occupied, factor))}
        return self._coarse[key]

    def query_coarse(self, positions: Tensor, times: Tensor | None, factor: int) -> Tensor:
        """Boolean ``[...]``: :meth:`coarse_occupied` at ``positions [..., 3]`` (outside the box: at the nearest
        border block)."""
        index, _ = self.cell_index(positions)
        index = index // factor
        bins = self.time_bin(times, index.shape[:-1])
        return self.coarse_occupied(factor)[bins, index[..., 0], index[..., 1], index[..., 2]]

    @torch.no_grad()
    def update(self, density_fn, step_size: float, fraction: float = 1.0, chunk: int = 65536) -> None:
        """Probe the cells :meth:`probed_cells` names (``fraction`` of them, every cell the first time) with
        ``density_fn(points [N, 3], times [N, 1]) -> [N]`` (static fields ignore the times), each at a random point
        and a random time of its bin, and refresh occupancy."""
        r = self.resolution
        flat = self.probed_cells(fraction)
        count = flat.shape[0]
        bins, spatial = flat // r**3, flat % r**3
        index = torch.stack([spatial // (r * r), (spatial // r) % r, spatial % r], dim=-1)
        points = self.aabb[0] + (index + torch.rand_like(index, dtype=torch.float32)) * self.cell_size
        times = ((bins + torch.rand_like(bins, dtype=torch.float32)) / self.time_bins)[:, None]
        probed = torch.cat([density_fn(points[i:i + chunk], times[i:i + chunk]).float()
                            for i in range(0, count, chunk)])
        current = self.density.view(-1)
        old = current[flat]
        current[flat] = torch.where(old < 0, probed, (old * self.decay).maximum(probed))
        self.refresh_occupancy(step_size)

    def probed_cells(self, fraction: float = 1.0) -> Tensor:
        """Flat indices ``[N]`` into ``density`` (bin-major) of the cells a refresh probes, each once: every cell
        at the first refresh (an unprobed cell counts as occupied); with one bin, ``fraction`` of them at random;
        with time bins, the cells occupied in any bin at every bin, and ``fraction`` of the others each at one
        random bin."""
        device, cells = self.density.device, self.resolution**3
        if bool((self.density < 0).any()):
            return torch.arange(self.time_bins * cells, device=device)
        count = max(1, int(cells * fraction))
        spatial = torch.randperm(cells, device=device)[:count] if count < cells else torch.arange(cells, device=device)
        if self.time_bins == 1:
            return spatial
        anywhen = self.occupied.any(dim=0).view(-1)  # [R^3]
        spatial = spatial[~anywhen[spatial]]
        elsewhere = torch.randint(0, self.time_bins, spatial.shape, device=device) * cells + spatial
        tracked = torch.arange(self.time_bins, device=device)[:, None] * cells + anywhen.nonzero()[:, 0]
        return torch.cat([tracked.reshape(-1), elsewhere])

    @torch.no_grad()
    def refresh_occupancy(self, step_size: float) -> None:
        """Occupancy from the cells' ``density`` as it now is (after a probe, or after the densities of several
        training processes were combined): a cell is occupied where its opacity over one step exceeds the
        threshold (or the mean, if lower), or where it was never probed; with time bins and ``dilate_bins``, each
        bin dilated by a cell within the bins' union; dilated by a cell with ``dilate``."""
        known = self.density >= 0
        threshold = self.threshold
        if not self.absolute and bool(known.any()):  # an unknown cell's -1 is clamped to an opacity of 0
            transmitted = self.density.clamp(min=0).mul_(-step_size).exp_().sum(dtype=torch.float64)
            threshold = min(threshold, (self.density.numel() - float(transmitted)) / int(known.sum()))
        # opacity above the threshold <=> density above this (no opacity of every cell to compare)
        occupied = ~known | (self.density > -math.log1p(-threshold) / step_size)
        if self.time_bins > 1 and self.dilate_bins:  # a bin's probes miss thin content more often than the
            # union's do (bench/time_bins.py: a jumpingjacks checkpoint's training rays, docs/experiments.md)
            occupied = dilated(occupied) & occupied.any(dim=0)
        if self.dilate:
            occupied = dilated(occupied)
        union = occupied.any(dim=0)
        self.merged = self.merge_share is not None and self.time_bins > 1 and \
            bins_share(occupied, union) > self.merge_share
        self.occupied = union.expand_as(occupied).clone() if self.merged else occupied
        self._coarse = {}
        self.occupied_aabb = self.bounds(union)

    @torch.no_grad()
    def refined(self, density_fn, step_size: float, threshold: float, time: float | None = None,
                chunk: int = 65536) -> "OccupancyGrid":
        """A grid of twice the resolution and one time bin, for rendering at ``time`` (None: a static field) with
        the field as it is now: each occupied cell of this grid (of ``time``'s bin) split in eight, each kept
        where ``density_fn(points [N, 3], times [N, 1] or None) -> [N]`` at its centre gives one step an opacity
        above ``threshold``, or where one of its 26 neighbours is (a centre probe can miss a sliver of content).

        What it saves: a grid refreshed during training marks a cell occupied where anything was at any time,
        and as a whole even where only a corner holds content (the union over a jumpingjacks clip at 64^3: 70 %
        of a render's density pass at samples whose opacity was below 1e-4). It never marks a cell this grid has
        empty, and its box is this grid's occupied box (a march starts where it did), so a march through it
        takes a subset of this grid's samples: those it drops lie where the probes saw nothing."""
        times = None if time is None else torch.tensor([[float(time)]], device=self.aabb.device)
        occupied = self.occupied[int(self.time_bin(times, torch.Size([1]))[0])]  # [R, R, R] of time's bin
        cells = occupied.nonzero()  # [C, 3]
        corners = torch.stack(torch.meshgrid(*[torch.arange(2, device=cells.device)] * 3, indexing="ij"), -1)
        fine = (cells[:, None, :] * 2 + corners.reshape(1, 8, 3)).reshape(-1, 3)  # [8C, 3] cells of the finer grid
        points = self.aabb[0] + (fine + 0.5) * (self.cell_size / 2)
        density = torch.cat([density_fn(part, None if times is None else times.expand(part.shape[0], 1)).float()
                             for part in points.split(chunk)]) if points.shape[0] else points[:, 0]
        resolution = 2 * self.resolution
        seen = torch.zeros((resolution,) * 3, dtype=torch.bool, device=occupied.device)
        kept = fine[1 - torch.exp(-density * step_size) > threshold]
        seen[kept[:, 0], kept[:, 1], kept[:, 2]] = True
        seen = dilated(seen)
        within = occupied.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
        grid = OccupancyGrid(self.aabb, resolution, self.decay, threshold, absolute=True).to(self.aabb.device)
        grid.occupied = (seen & within)[None]  # set, never refreshed
        cell_density = torch.zeros_like(seen, dtype=torch.float32)  # the probes, for a march's predicted stops
        cell_density[fine[:, 0], fine[:, 1], fine[:, 2]] = density
        grid.density = cell_density[None]
        grid.occupied_aabb = self.occupied_aabb.clone()
        return grid

    def bounds(self, occupied: Tensor) -> Tensor:
        """``[2, 3]`` box around the ``occupied [R, R, R]`` cells (a zero-size box at the centre when none is)."""
        cells = occupied.nonzero()
        if cells.shape[0] == 0:
            centre = self.aabb.mean(dim=0)
            return torch.stack([centre, centre])
        return self.aabb[0] + torch.stack([cells.amin(dim=0), cells.amax(dim=0) + 1]).float() * self.cell_size

    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())
