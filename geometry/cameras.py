"""Batched pinhole cameras with optional OpenCV distortion, built on ``kornia.geometry.camera.PinholeCamera``.

Vocabulary: ``K`` is the 3x3 intrinsic matrix (pixels from normalised camera coordinates), ``c2w`` the
camera-to-world rigid transform in OpenCV axes, ``w2c`` its inverse (kornia's "extrinsics"). ``distortion``
holds OpenCV's ``(k1, k2, p1, p2)`` per camera, or is ``None`` for an ideal pinhole.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.geometry.camera import PinholeCamera
from torch import Tensor

from geometry.conventions import rigid_inverse
from geometry.errors import InputError

RIGID_TOLERANCE = 1e-4


def check_rigid(c2w: Tensor, name: str = "c2w") -> None:
    """Raise :class:`InputError` unless every ``c2w [N, 4, 4]`` is a proper rigid transform."""
    if c2w.ndim < 2 or c2w.shape[-2:] != (4, 4):
        raise InputError(f"{name} must have shape [..., 4, 4], got {tuple(c2w.shape)}")
    if not torch.isfinite(c2w).all():
        raise InputError(f"{name} contains NaN or Inf values")
    rotation = c2w[..., :3, :3].double()
    eye = torch.eye(3, dtype=torch.float64)
    orthogonality = (rotation.transpose(-1, -2) @ rotation - eye).abs().amax(dim=(-1, -2))
    bottom = (c2w[..., 3, :].double() - c2w.new_tensor([0, 0, 0, 1]).double()).abs().amax(dim=-1)
    det = torch.linalg.det(rotation)
    bad = (orthogonality > RIGID_TOLERANCE) | (bottom > RIGID_TOLERANCE) | (det < 0)
    if bad.any():
        index = int(bad.flatten().nonzero()[0])
        raise InputError(
            f"{name}[{index}] is not a rigid transform (rotation must be orthonormal with det +1 and the last row "
            f"[0, 0, 0, 1]); scale or shear belongs in the scene normalisation, not the pose"
        )


def _as_batch(value, n: int, name: str, dtype: torch.dtype) -> Tensor:
    tensor = torch.as_tensor(value, dtype=dtype)
    if tensor.ndim == 0:
        tensor = tensor.expand(n)
    if tensor.shape != (n,):
        raise InputError(f"{name} must be a scalar or have one value per camera ({n}), got shape {tuple(tensor.shape)}")
    return tensor.clone()


@dataclass(frozen=True)
class Cameras:
    """``N`` cameras. Build with :meth:`from_params`; index with ``cameras[idx]``.

    Attributes:
        pinhole: kornia camera holding ``intrinsics [N, 4, 4]`` and ``extrinsics = w2c [N, 4, 4]``.
        c2w: camera-to-world ``[N, 4, 4]``, OpenCV axes (the exact rigid inverse of the extrinsics).
        distortion: OpenCV ``(k1, k2, p1, p2)`` as ``[N, 4]``, or ``None``.
    """

    pinhole: PinholeCamera
    c2w: Tensor
    distortion: Tensor | None = None

    @classmethod
    def from_params(cls, fx, fy, cx, cy, width, height, c2w: Tensor, distortion=None) -> "Cameras":
        """Cameras from focal lengths and principal point in pixels, image size and ``c2w [N, 4, 4]``.

        Scalars broadcast over the ``N`` cameras; ``distortion`` is ``[4]`` or ``[N, 4]`` (k1, k2, p1, p2).
        """
        c2w = torch.as_tensor(c2w)
        if c2w.ndim == 2:
            c2w = c2w[None]
        dtype = c2w.dtype if c2w.is_floating_point() else torch.float32
        c2w = c2w.to(dtype)
        check_rigid(c2w)
        n = c2w.shape[0]
        fx, fy, cx, cy = (_as_batch(v, n, name, dtype) for v, name in ((fx, "fx"), (fy, "fy"), (cx, "cx"), (cy, "cy")))
        width = _as_batch(width, n, "width", dtype)
        height = _as_batch(height, n, "height", dtype)
        if not (torch.isfinite(fx).all() and torch.isfinite(fy).all()) or (fx <= 0).any() or (fy <= 0).any():
            raise InputError(f"focal lengths must be positive and finite, got fx={fx.tolist()[:4]} fy={fy.tolist()[:4]}")
        if (width < 1).any() or (height < 1).any() or (width != width.round()).any() or (height != height.round()).any():
            raise InputError(f"image size must be a positive whole number of pixels, got {width.tolist()[:4]} x "
                             f"{height.tolist()[:4]}")
        intrinsics = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
        intrinsics[:, 0, 0], intrinsics[:, 1, 1], intrinsics[:, 0, 2], intrinsics[:, 1, 2] = fx, fy, cx, cy
        if distortion is not None:
            distortion = torch.as_tensor(distortion, dtype=dtype)
            distortion = distortion.expand(n, 4).clone() if distortion.shape == (4,) else distortion
            if distortion.shape != (n, 4) or not torch.isfinite(distortion).all():
                raise InputError(f"distortion must be finite (k1, k2, p1, p2) as [4] or [{n}, 4], got "
                                 f"{tuple(distortion.shape)}")
            if not distortion.any():
                distortion = None
        pinhole = PinholeCamera(intrinsics, rigid_inverse(c2w), height, width)
        return cls(pinhole=pinhole, c2w=c2w, distortion=distortion)

    def __len__(self) -> int:
        return self.c2w.shape[0]

    def __getitem__(self, index) -> "Cameras":
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        p = self.pinhole
        pinhole = PinholeCamera(p.intrinsics[index], p.extrinsics[index], p.height[index], p.width[index])
        dist = None if self.distortion is None else self.distortion[index]
        return Cameras(pinhole=pinhole, c2w=self.c2w[index], distortion=dist)

    def to(self, device=None, dtype=None) -> "Cameras":
        p = self.pinhole
        move = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        pinhole = PinholeCamera(move(p.intrinsics), move(p.extrinsics), move(p.height), move(p.width))
        dist = None if self.distortion is None else move(self.distortion)
        return Cameras(pinhole=pinhole, c2w=move(self.c2w), distortion=dist)

    @property
    def K(self) -> Tensor:  # [N, 3, 3]
        return self.pinhole.intrinsics[:, :3, :3]

    @property
    def K_inv(self) -> Tensor:  # [N, 3, 3]
        return self.pinhole.intrinsics_inverse()[:, :3, :3]

    @property
    def w2c(self) -> Tensor:  # [N, 4, 4]
        return self.pinhole.extrinsics

    @property
    def width(self) -> Tensor:  # [N] long
        return self.pinhole.width.round().long()

    @property
    def height(self) -> Tensor:  # [N] long
        return self.pinhole.height.round().long()

    @property
    def centers(self) -> Tensor:  # [N, 3] camera positions in world space
        return self.c2w[:, :3, 3]

    def project(self, points_world: Tensor) -> Tensor:
        """Pixel coordinates ``[N, P, 2]`` of world points ``[N, P, 3]`` (one point set per camera), distorted
        when the cameras have distortion. Pixel centres are at integer + 0.5 (see docs/CONVENTIONS.md)."""
        from kornia.geometry.calibration import distort_points

        pixels = self.pinhole.project(points_world)
        if self.distortion is not None:
            pixels = distort_points(pixels, self.K, self.distortion)
        return pixels

    def scaled(self, factor: float) -> "Cameras":
        """The same cameras for images resized by ``factor`` (e.g. 0.5 for a 2x downscale)."""
        if factor <= 0:
            raise InputError(f"scale factor must be positive, got {factor}")
        K = self.K
        return Cameras.from_params(
            K[:, 0, 0] * factor, K[:, 1, 1] * factor, K[:, 0, 2] * factor, K[:, 1, 2] * factor,
            (self.width * factor).round(), (self.height * factor).round(), self.c2w, self.distortion,
        )
