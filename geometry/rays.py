"""Rays through pixel centres, for whole images and for random pixel batches across many cameras.

A pixel with integer indices ``(x, y)`` (x along the width, y along the height) is the square
``[x, x+1] x [y, y+1]`` in continuous image coordinates; its ray goes through the centre ``(x + 0.5, y + 0.5)``.
Directions are ``R_c2w @ K^-1 [u, v, 1]^T`` (for a distorted camera, ``[u, v]`` is first undistorted), so a
direction's camera-space z is 1 and a ray parameter ``t`` is the z-depth in that camera: ``t = near`` is the
plane ``z = near``. ``viewdirs`` are the unit-length directions that view-dependent colour is conditioned on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from geometry.cameras import Cameras
from geometry.errors import InputError

UNDISTORT_ITERATIONS = 20  # fixed-point iterations; converges to < 1e-7 px for the distortions COLMAP fits


@dataclass(frozen=True)
class RayBundle:
    """Rays with any batch shape ``[...]``. ``times`` in [0, 1] for dynamic scenes, else ``None``."""

    origins: Tensor  # [..., 3] world space
    directions: Tensor  # [..., 3] world space, camera-z component 1 (not unit)
    viewdirs: Tensor  # [..., 3] unit length
    near: Tensor  # [..., 1]
    far: Tensor  # [..., 1]
    times: Tensor | None = None  # [..., 1]
    # [..., 1] in [0, 1): where a training ray's first stratified sample sits within its first step (drawn with
    # the batch, so a batch is one generator's draw); None: the renderer draws it
    jitter: Tensor | None = None

    @property
    def shape(self) -> torch.Size:
        return self.origins.shape[:-1]

    def reshape(self, *shape: int) -> "RayBundle":
        return self.map(lambda t: t.reshape(*shape, t.shape[-1]))

    def __getitem__(self, index) -> "RayBundle":
        return self.map(lambda t: t[index])

    def map(self, fn) -> "RayBundle":
        """Apply ``fn`` to every tensor field (None stays None)."""
        return RayBundle(**{k: (None if v is None else fn(v)) for k, v in self.__dict__.items()})

    def with_times(self, times: Tensor | float) -> "RayBundle":
        """The same rays at ``times`` (a float or ``[..., 1]``); times must lie in [0, 1]."""
        times = torch.as_tensor(times, dtype=self.origins.dtype, device=self.origins.device)
        times = times.expand(*self.shape, 1) if times.ndim == 0 else times
        check_times(times)
        return replace(self, times=times)

    def points(self, t: Tensor) -> Tensor:
        """World points ``[..., S, 3]`` at ray parameters ``t [..., S]``."""
        return self.origins[..., None, :] + t[..., :, None] * self.directions[..., None, :]


def check_times(times: Tensor) -> None:
    if not torch.isfinite(times).all() or (times < 0).any() or (times > 1).any():
        lo, hi = float(times.min()), float(times.max())
        raise InputError(f"times must lie in [0, 1] (0 = first frame, 1 = last), got values in [{lo:.4g}, {hi:.4g}]")


def check_near_far(near: float, far: float) -> None:
    if not (near >= 0 and far > near):
        raise InputError(f"need 0 <= near < far, got near={near} far={far}")


def pixel_grid(height: int, width: int, device=None) -> Tensor:
    """Integer pixel indices ``[H, W, 2]`` as float, ``[..., 0]`` = x (column), ``[..., 1]`` = y (row)."""
    if height < 1 or width < 1:
        raise InputError(f"image size must be at least 1x1, got {width}x{height}")
    ys, xs = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=-1).float()


def undistort_pixels(pixels: Tensor, K: Tensor, distortion: Tensor) -> Tensor:
    """Undistorted pixel coordinates ``[R, 2]`` of distorted ``pixels [R, 2]``, per-ray ``K [R, 3, 3]`` and
    OpenCV ``distortion [R, 4]`` (k1, k2, p1, p2); kornia's iterative inverse of its ``distort_points``."""
    from kornia.geometry.calibration import undistort_points

    out = undistort_points(pixels[:, None, :], K, distortion, num_iters=UNDISTORT_ITERATIONS)
    return out[:, 0, :]


def rays_from_pixels(
    cameras: Cameras,
    camera_indices: Tensor,  # [R] long
    pixels: Tensor,  # [R, 2] continuous (x, y); pixel centres are integer + 0.5
    near: float,
    far: float,
    times: Tensor | None = None,  # [R, 1]
) -> RayBundle:
    """Rays ``[R]`` through continuous pixel coordinates of the cameras ``camera_indices``."""
    check_near_far(near, far)
    K = cameras.K[camera_indices]
    if cameras.distortion is not None:
        pixels = undistort_pixels(pixels, K, cameras.distortion[camera_indices])
    # K^-1 [u, v, 1]^T written out for a zero-skew K: ((u - cx) / fx, (v - cy) / fy, 1).
    x = (pixels[:, 0] - K[:, 0, 2]) / K[:, 0, 0]
    y = (pixels[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    dirs_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    c2w = cameras.c2w[camera_indices]
    directions = (c2w[:, :3, :3] @ dirs_cam[:, :, None])[:, :, 0]
    origins = c2w[:, :3, 3].expand_as(directions)
    ones = torch.ones_like(x)[:, None]
    if times is not None:
        check_times(times)
    return RayBundle(
        origins=origins,
        directions=directions,
        viewdirs=torch.nn.functional.normalize(directions, dim=-1),
        near=ones * near,
        far=ones * far,
        times=times,
    )


def image_rays(cameras: Cameras, index: int, near: float, far: float, time: float | None = None) -> RayBundle:
    """All rays ``[H, W]`` of camera ``index``, through pixel centres."""
    height, width = int(cameras.height[index]), int(cameras.width[index])
    pixels = (pixel_grid(height, width, device=cameras.c2w.device) + 0.5).reshape(-1, 2).to(cameras.c2w.dtype)
    indices = torch.full((pixels.shape[0],), index, dtype=torch.long, device=pixels.device)
    times = None if time is None else torch.full((pixels.shape[0], 1), float(time), dtype=pixels.dtype)
    return rays_from_pixels(cameras, indices, pixels, near, far, times).reshape(height, width)


def sample_pixels(cameras: Cameras, num_rays: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """``num_rays`` pixels drawn uniformly over all pixels of all cameras (images of different sizes welcome).

    Returns ``(camera_indices [R] long, pixel_indices [R, 2] long (x, y))``; add 0.5 for the pixel centres.
    """
    if num_rays < 1:
        raise InputError(f"num_rays must be at least 1, got {num_rays}")
    return _uniform_positions(cameras.width, cameras.height, num_rays, generator)


def sample_patches(cameras: Cameras, num_patches: int, size: int, generator: torch.Generator | None = None
                   ) -> tuple[Tensor, Tensor]:
    """``num_patches`` squares of ``size x size`` pixels, each inside one image, their corners drawn uniformly
    over all the places a patch fits (RobustNeRF's patch batches: a loss can tell a blob from scattered pixels).

    Returns ``(camera_indices [P * size^2] long, pixel_indices [P * size^2, 2] long (x, y))``, each patch's
    pixels consecutive and row by row; ``size`` 1 draws what :func:`sample_pixels` draws.
    """
    if num_patches < 1 or size < 1:
        raise InputError(f"num_patches and size must be at least 1, got {num_patches} and {size}")
    if bool(((cameras.width < size) | (cameras.height < size)).any()):
        raise InputError(f"a {size}x{size} ray patch does not fit in the smallest image "
                         f"({int(cameras.width.min())}x{int(cameras.height.min())}); use a smaller patch")
    camera_indices, corners = _uniform_positions(cameras.width - size + 1, cameras.height - size + 1, num_patches,
                                                 generator)
    offsets = torch.stack(torch.meshgrid(torch.arange(size), torch.arange(size), indexing="xy"), -1).reshape(-1, 2)
    pixels = (corners[:, None, :] + offsets[None]).reshape(-1, 2)  # [P * size^2, 2]
    return camera_indices.repeat_interleave(size * size), pixels


def _uniform_positions(widths: Tensor, heights: Tensor, count: int, generator: torch.Generator | None
                       ) -> tuple[Tensor, Tensor]:
    """``count`` positions ``(image [N], (x, y) [N, 2])`` uniform over the ``widths[i] x heights[i]`` grids."""
    counts = widths * heights
    if bool((counts == counts[0]).all()):  # common case: one image size, no search needed
        flat = torch.randint(0, int(counts.sum()), (count,), generator=generator)
        camera_indices = flat // counts[0]
        local = flat % counts[0]
    else:
        offsets = torch.cumsum(counts, 0)
        flat = torch.randint(0, int(offsets[-1]), (count,), generator=generator)
        camera_indices = torch.searchsorted(offsets, flat, right=True)
        local = flat - (offsets - counts)[camera_indices]
    w = widths[camera_indices]
    return camera_indices, torch.stack([local % w, local // w], dim=-1)
