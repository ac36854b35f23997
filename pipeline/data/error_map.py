"""Training rays drawn where the model is still wrong (instant-ngp's error map).

Each training image is cut into square tiles; a tile keeps a running mean of the squared error of the training
rays that fell in it. A share of every batch is then drawn with probability proportional to that error (a tile
by its error, a pixel uniformly inside it), the rest uniformly as before. What is rare and hard, a small moving
object (0.1-2 % of a frame) or a thin edge, is then seen in many more steps than its share of the pixels.

The loss is not reweighted: the batch leans towards the hard pixels on purpose (instant-ngp does not correct for
it either). Every draw comes from the batch's generator and the map is updated from the whole batch's errors, so
every process that holds the same map draws the same batch (see :func:`pipeline.train_loop.training_batch`), and a
checkpoint carries the map so a resumed run draws what it would have drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from geometry import Cameras
from geometry.rays import sample_pixels

TILES_ALONG = 32  # an image's longer side is cut into about this many tiles
UPDATE_RATE = 0.25  # a tile's error moves this share of the way towards the mean error of a batch's rays in it


@dataclass
class ErrorMap:
    error: Tensor  # [N, rows, cols] float32: each tile's running squared error (0 until a ray fell in it)
    seen: Tensor  # [N, rows, cols] bool: some ray has fallen in the tile
    tile: int  # pixels along a tile's side
    cameras: Cameras  # the images' cameras (their sizes)

    @classmethod
    def for_cameras(cls, cameras: Cameras, tiles_along: int = TILES_ALONG) -> "ErrorMap":
        """An empty map over the images of ``cameras`` (images of different sizes share one tile grid; tiles past
        an image's edge are never drawn)."""
        widths, heights = cameras.width.long(), cameras.height.long()
        tile = max(1, math.ceil(int(max(widths.max(), heights.max())) / tiles_along))
        shape = (len(widths), math.ceil(int(heights.max()) / tile), math.ceil(int(widths.max()) / tile))
        return cls(torch.zeros(shape), torch.zeros(shape, dtype=torch.bool), tile, cameras)

    def _cells(self, camera_indices: Tensor, pixels: Tensor) -> Tensor:
        rows, cols = self.error.shape[1:]
        return (camera_indices * rows + pixels[:, 1] // self.tile) * cols + pixels[:, 0] // self.tile

    def draw(self, count: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """``count`` pixels ``(camera_indices [count] long, pixels [count, 2] long (x, y))``, a tile with
        probability proportional to its error; uniform over all pixels while no tile has an error yet."""
        weights = self.error.reshape(-1)
        if not bool((weights > 0).any()):
            return sample_pixels(self.cameras, count, generator)
        cells = torch.multinomial(weights, count, replacement=True, generator=generator)
        rows, cols = self.error.shape[1:]
        camera_indices, within = cells // (rows * cols), cells % (rows * cols)
        corner = torch.stack((within % cols, within // cols), -1) * self.tile  # (x, y) of the tile's corner
        size = torch.stack((self.cameras.width[camera_indices], self.cameras.height[camera_indices]), -1).long()
        extent = torch.clamp(size - corner, max=self.tile)  # a tile cut by the image's edge: its part inside
        offset = (torch.rand(count, 2, generator=generator) * extent).long()
        return camera_indices, corner + torch.minimum(offset, extent - 1)

    @torch.no_grad()
    def update(self, camera_indices: Tensor, pixels: Tensor, errors: Tensor, rate: float = UPDATE_RATE) -> None:
        """Fold a batch's squared errors ``[R]`` at its pixels into the map: each tile a ray fell in moves
        ``rate`` of the way towards the mean error of those rays (a tile seen for the first time takes it)."""
        cells = self._cells(camera_indices, pixels)
        total = torch.bincount(cells, weights=errors.double(), minlength=self.error.numel())
        count = torch.bincount(cells, minlength=self.error.numel())
        hit = count > 0
        mean = (total[hit] / count[hit]).float()
        error, seen = self.error.view(-1), self.seen.view(-1)
        error[hit] = torch.where(seen[hit], error[hit] + rate * (mean - error[hit]), mean)
        seen[hit] = True

    def state_dict(self) -> dict:
        return {"error": self.error.clone(), "seen": self.seen.clone(), "tile": self.tile}

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["error"].shape) != tuple(self.error.shape) or int(state["tile"]) != self.tile:
            raise ValueError(f"an error map of {tuple(state['error'].shape)} tiles of {state['tile']} px does not fit "
                             f"these images ({tuple(self.error.shape)} tiles of {self.tile} px)")
        self.error.copy_(state["error"])
        self.seen.copy_(state["seen"])


class DrawnBatch(NamedTuple):
    """A batch's pixels: ``camera_indices [B]`` long, ``pixels [B, 2]`` long (x, y), ``by_error [B]`` bool."""
    camera_indices: Tensor
    pixels: Tensor
    by_error: Tensor


def mixed_draw(error_map: ErrorMap, count: int, share: float, generator: torch.Generator | None = None
               ) -> DrawnBatch:
    """A batch of ``count`` pixels, ``round(share * count)`` of them drawn by error (at most ``count - 1``: at
    least one uniform ray) and the rest uniformly, in a random order (so each process's slice of the batch holds
    both kinds alike)."""
    by_error = min(round(count * share), count - 1)
    parts = [sample_pixels(error_map.cameras, count - by_error, generator)]
    if by_error:
        parts.append(error_map.draw(by_error, generator))
    order = torch.randperm(count, generator=generator)
    camera_indices, pixels = (torch.cat(column)[order] for column in zip(*parts))
    return DrawnBatch(camera_indices, pixels, (torch.arange(count) >= count - by_error)[order])
