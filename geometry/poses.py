"""Pose alignment and errors: Umeyama Sim(3) alignment, absolute trajectory error, rotation error.

Used to score recovered camera trajectories against ground truth, which are only defined up to a similarity
(scale, rotation, translation) when they come from structure from motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geometry.errors import InputError


@dataclass(frozen=True)
class Sim3:
    """``x -> scale * rotation @ x + translation``."""

    scale: float
    rotation: Tensor  # [3, 3]
    translation: Tensor  # [3]

    def apply_points(self, points: Tensor) -> Tensor:  # [..., 3] -> [..., 3]
        return self.scale * points @ self.rotation.T.to(points) + self.translation.to(points)

    def apply_c2w(self, c2w: Tensor) -> Tensor:
        """Move cameras ``c2w [..., 4, 4]`` with the similarity; scale changes positions, not orientations."""
        out = c2w.clone()
        out[..., :3, :3] = self.rotation.to(c2w) @ c2w[..., :3, :3]
        out[..., :3, 3] = self.apply_points(c2w[..., :3, 3])
        return out


def umeyama(source: Tensor, target: Tensor, with_scale: bool = True) -> Sim3:
    """Similarity minimising ``sum |target - (s R source + t)|^2`` (Umeyama 1991), ``source, target [N, 3]``."""
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise InputError(f"alignment needs two [N, 3] point sets of equal shape, got {tuple(source.shape)} and "
                         f"{tuple(target.shape)}")
    if source.shape[0] < 3:
        raise InputError(f"alignment needs at least 3 corresponding points, got {source.shape[0]}")
    src, dst = source.double(), target.double()
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    covariance = dst_c.T @ src_c / src.shape[0]
    U, S, Vh = torch.linalg.svd(covariance)
    sign = torch.ones(3, dtype=torch.float64)
    if torch.linalg.det(U) * torch.linalg.det(Vh) < 0:  # keep a proper rotation (no reflection)
        sign[2] = -1.0
    rotation = U @ torch.diag(sign) @ Vh
    variance = src_c.pow(2).sum(1).mean()
    if variance <= 0:
        raise InputError("alignment source points are all identical; the cameras did not move")
    scale = float((S * sign).sum() / variance) if with_scale else 1.0
    translation = mu_dst - scale * rotation @ mu_src
    return Sim3(scale=scale, rotation=rotation, translation=translation)


def absolute_trajectory_error(estimated: Tensor, reference: Tensor, align: bool = True) -> float:
    """RMSE of camera positions ``[N, 3]`` after (optional) Sim(3) alignment of ``estimated`` onto ``reference``."""
    if align:
        estimated = umeyama(estimated, reference).apply_points(estimated.double())
    return float((estimated.double() - reference.double()).norm(dim=-1).pow(2).mean().sqrt())


def rotation_error_deg(rotation_a: Tensor, rotation_b: Tensor) -> Tensor:
    """Geodesic angle in degrees ``[...]`` between rotations ``[..., 3, 3]``."""
    relative = rotation_a.double().transpose(-1, -2) @ rotation_b.double()
    # atan2(sin, cos) rather than acos(cos): accurate for the tiny angles a good reconstruction has.
    cos = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = relative - relative.transpose(-1, -2)
    sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1).norm(dim=-1) / 2
    return torch.rad2deg(torch.atan2(sin, cos))


@dataclass(frozen=True)
class TrajectoryComparison:
    alignment: Sim3  # estimated world -> reference world
    rotation_deg: Tensor  # [N] per-camera orientation error after alignment
    position_error: Tensor  # [N] per-camera position error after alignment, in reference units
    extent: float  # the reference trajectory's extent: the largest distance between two of its cameras

    def summary(self) -> dict:
        relative = self.position_error / self.extent
        return {"cameras": int(self.rotation_deg.numel()),
                "rotation_median_deg": float(self.rotation_deg.median()),
                "rotation_max_deg": float(self.rotation_deg.max()),
                "position_median_fraction_of_extent": float(relative.median()),
                "position_max_fraction_of_extent": float(relative.max()),
                "extent": self.extent, "scale": self.alignment.scale}


def compare_trajectories(estimated_c2w: Tensor, reference_c2w: Tensor) -> TrajectoryComparison:
    """Align ``estimated_c2w [N, 4, 4]`` onto ``reference_c2w [N, 4, 4]`` (same camera axes) with the Sim(3)
    that best maps camera centres onto each other, then measure every camera's orientation and position error."""
    if estimated_c2w.shape != reference_c2w.shape or estimated_c2w.shape[1:] != (4, 4):
        raise InputError(f"comparing trajectories needs two [N, 4, 4] pose sets, got {tuple(estimated_c2w.shape)} "
                         f"and {tuple(reference_c2w.shape)}")
    alignment = umeyama(estimated_c2w[:, :3, 3].double(), reference_c2w[:, :3, 3].double())
    aligned = alignment.apply_c2w(estimated_c2w.double())
    reference = reference_c2w.double()
    extent = float(torch.cdist(reference[:, :3, 3], reference[:, :3, 3]).max())
    if extent <= 0:
        raise InputError("the reference cameras do not move; a trajectory comparison needs a moving camera")
    return TrajectoryComparison(alignment=alignment,
                                rotation_deg=rotation_error_deg(aligned[:, :3, :3], reference[:, :3, :3]),
                                position_error=(aligned[:, :3, 3] - reference[:, :3, 3]).norm(dim=-1),
                                extent=extent)
