"""Put a reconstructed scene into the box the models expect.

Structure from motion returns poses in an arbitrary frame: any origin, any scale, any up. ``normalize_scene``
finds the similarity ``x -> s R (x - c)`` that puts the scene's up (the mean of the cameras' up vectors) on +z,
its centre (where inward-looking cameras look, else the middle of the sparse points) at the origin, and its
robust extent (the sparse points near the cameras' subject) in [-1, 1]^3. It also derives the scene box and
near/far bounds for the rays from the points. Pure functions of tensors; the transform is returned so poses and
points can be mapped back.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geometry.errors import InputError
from geometry.paths import closest_point_to_axes
from geometry.poses import Sim3

Z_UP = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class SceneNormalization:
    transform: Sim3  # original world -> normalised world
    aabb: Tensor  # [2, 3] scene box in the normalised world, inside [-1, 1]^3
    near: float
    far: float

    def matrix(self) -> Tensor:
        """The similarity as a 4x4 matrix ``[s R | t]`` (float64)."""
        out = torch.eye(4, dtype=torch.float64)
        out[:3, :3] = self.transform.scale * self.transform.rotation.double()
        out[:3, 3] = self.transform.translation.double()
        return out


def rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """The smallest rotation ``[3, 3]`` taking unit vector ``a [3]`` onto unit vector ``b [3]``."""
    a, b = torch.nn.functional.normalize(a.double(), dim=0), torch.nn.functional.normalize(b.double(), dim=0)
    v, c = torch.linalg.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = torch.linalg.cross(a, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
        if axis.norm() < 1e-6:
            axis = torch.linalg.cross(a, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
        axis = torch.nn.functional.normalize(axis, dim=0)
        return 2 * axis[:, None] * axis[None, :] - torch.eye(3, dtype=torch.float64)
    skew = torch.tensor([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + skew + skew @ skew / (1 + c)


def cameras_look_inward(c2w: Tensor, center: Tensor, min_fraction: float = 0.75) -> bool:
    """Whether ``center [3]`` lies in front of at least ``min_fraction`` of the OpenCV cameras ``c2w [N, 4, 4]``."""
    in_front = ((center - c2w[:, :3, 3]) * c2w[:, :3, 2]).sum(-1) > 0
    return float(in_front.double().mean()) >= min_fraction


def scene_center(c2w: Tensor, points: Tensor) -> Tensor:
    """Where the cameras look when they look inward (the point nearest all optical axes), else the median of
    the sparse points ``points [P, 3]`` (forward-facing or walk-through captures)."""
    c2w = c2w.double()
    forward = torch.nn.functional.normalize(c2w[:, :3, 2], dim=-1)
    projector = torch.eye(3, dtype=torch.float64) - forward[:, :, None] * forward[:, None, :]
    eigenvalues = torch.linalg.eigvalsh(projector.sum(0))
    if eigenvalues[0] / eigenvalues[-1] > 1e-3:
        focus = closest_point_to_axes(c2w[:, :3, 3], forward)
        if cameras_look_inward(c2w, focus):
            return focus
    return points.double().median(dim=0).values


def normalize_scene(c2w: Tensor, points: Tensor, percentile: float = 0.02, margin: float = 0.05) -> SceneNormalization:
    """The normalisation of cameras ``c2w [N, 4, 4]`` (OpenCV) and sparse points ``points [P, 3]``.

    The box is the ``percentile`` .. ``1 - percentile`` range of the points per axis (outliers and far
    background do not stretch it), restricted for inward-looking captures to points within twice the median
    camera distance of the centre, and grown by ``margin``; the scale maps its largest half-extent to 1.
    ``near`` is 80 % of the closest point depth any camera sees; ``far`` reaches the farthest box corner.
    """
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or c2w.shape[0] < 2:
        raise InputError(f"normalising a scene needs at least 2 cameras [N, 4, 4], got {tuple(c2w.shape)}")
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 8:
        raise InputError(f"normalising a scene needs at least 8 sparse points [P, 3], got {tuple(points.shape)}")
    c2w, points = c2w.double(), points.double()
    up = torch.nn.functional.normalize(-c2w[:, :3, 1].mean(0), dim=0)
    rotation = rotation_between(up, torch.tensor(Z_UP, dtype=torch.float64))
    center = scene_center(c2w, points)
    distances = (c2w[:, :3, 3] - center).norm(dim=-1)
    radius = 2.0 * float(distances.median())
    selected = points
    if cameras_look_inward(c2w, center):
        near_subject = (points - center).norm(dim=-1) < radius
        if int(near_subject.sum()) >= 8:
            selected = points[near_subject]
    local = (selected - center) @ rotation.T
    low = torch.quantile(local, percentile, dim=0)
    high = torch.quantile(local, 1 - percentile, dim=0)
    pad = margin * (high - low)
    low, high = low - pad, high + pad
    half_extent = float(torch.maximum(low.abs(), high.abs()).max())
    if half_extent <= 0:
        raise InputError("the sparse points have no extent; the reconstruction is degenerate")
    scale = 1.0 / half_extent
    transform = Sim3(scale=scale, rotation=rotation, translation=-scale * rotation @ center)
    aabb = torch.stack([low, high]) * scale

    cams = transform.apply_c2w(c2w)
    world = transform.apply_points(points)
    depths = ((world[None, :, :] - cams[:, None, :3, 3]) * cams[:, None, :3, 2]).sum(-1)  # [N, P]
    positive = depths[depths > 0]
    near = 0.8 * float(torch.quantile(positive, 0.01)) if positive.numel() else 0.01
    corners = torch.stack(torch.meshgrid(*[aabb[:, k] for k in range(3)], indexing="ij"), dim=-1).reshape(-1, 3)
    far = float((corners[None, :, :] - cams[:, None, :3, 3]).norm(dim=-1).max())
    return SceneNormalization(transform=transform, aabb=aabb.float(), near=max(near, 1e-3), far=far)
