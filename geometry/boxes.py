"""Axis-aligned scene boxes ``aabb [2, 3]`` (min corner, max corner, world units): mapping into them, fitting a
cube around them, where rays enter and leave them."""

from __future__ import annotations

import torch
from torch import Tensor

from geometry.rays import RayBundle


def normalize_to_box(positions: Tensor, aabb: Tensor) -> Tensor:
    """Map world positions in the scene box ``aabb [2, 3]`` to [-1, 1]^3 (the encodings' input range)."""
    return (positions - aabb[0]) / (aabb[1] - aabb[0]) * 2 - 1


def enclosing_cube(aabb: Tensor) -> Tensor:
    """The cube ``[2, 3]`` centred on ``aabb [2, 3]`` whose side is the box's longest: a grid over it has cubic
    cells, so a flat scene (a table top, a ground plane) does not force steps as short as its thinnest side."""
    centre, half = aabb.mean(dim=0), (aabb[1] - aabb[0]).max() / 2
    return torch.stack([centre - half, centre + half])


def ray_box_interval(rays: RayBundle, aabb: Tensor) -> tuple[Tensor, Tensor]:
    """Entry and exit ``t [R, 1]`` of rays in the box ``aabb [2, 3]`` (slab method), clipped to near/far;
    rays that miss get ``t_enter >= t_exit``."""
    inverse = 1.0 / torch.where(rays.directions.abs() < 1e-12, torch.full_like(rays.directions, 1e-12),
                                rays.directions)
    t0 = (aabb[0] - rays.origins) * inverse
    t1 = (aabb[1] - rays.origins) * inverse
    t_enter = torch.minimum(t0, t1).amax(dim=-1, keepdim=True).maximum(rays.near)
    t_exit = torch.maximum(t0, t1).amin(dim=-1, keepdim=True).minimum(rays.far)
    return t_enter, t_exit
