"""Camera-convention converters: the only place where axes are flipped.

Inside vidnerf every pose is a camera-to-world matrix ``c2w`` in OpenCV axes (x right, y down, z forward),
as written in ``docs/CONVENTIONS.md``. Files from other tools are converted at the loader with one of:

- OpenGL / Blender / nerfstudio / instant-ngp ``c2w`` (x right, y up, z backward) <-> OpenCV ``c2w``;
- COLMAP ``cam_from_world`` (world-to-camera; quaternion ``(w, x, y, z)`` + translation, or a
  ``pycolmap.Rigid3d``) <-> OpenCV ``c2w``;
- viser's browser camera (``wxyz`` and ``position``: camera-to-world in OpenCV axes already, with a vertical field
  of view and an aspect ratio, no principal-point offset) <-> OpenCV ``c2w`` and a pinhole ``K``.

All functions take and return tensors with arbitrary leading batch dimensions.
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

from geometry.errors import InputError

# Flipping the camera's y and z axes maps OpenGL camera axes to OpenCV ones and back (an involution).
_FLIP_YZ = (1.0, -1.0, -1.0)


def opengl_to_opencv_c2w(c2w_gl: Tensor) -> Tensor:
    """OpenGL/Blender/nerfstudio ``c2w [..., 4, 4]`` -> OpenCV ``c2w [..., 4, 4]`` (camera y and z negated)."""
    flip = c2w_gl.new_tensor(_FLIP_YZ)
    out = c2w_gl.clone()
    out[..., :3, :3] = c2w_gl[..., :3, :3] * flip
    return out


def opencv_to_opengl_c2w(c2w_cv: Tensor) -> Tensor:
    """OpenCV ``c2w [..., 4, 4]`` -> OpenGL/Blender/nerfstudio ``c2w [..., 4, 4]``; the inverse of the above."""
    return opengl_to_opencv_c2w(c2w_cv)


def rigid_inverse(transform: Tensor) -> Tensor:
    """Inverse of rigid ``[..., 4, 4]`` transforms, exact (R^T, -R^T t) rather than a general matrix inverse."""
    rotation = transform[..., :3, :3]
    translation = transform[..., :3, 3:]
    out = torch.zeros_like(transform)
    out[..., :3, :3] = rotation.transpose(-1, -2)
    out[..., :3, 3:] = -rotation.transpose(-1, -2) @ translation
    out[..., 3, 3] = 1.0
    return out


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Homogeneous ``[..., 4, 4]`` from ``rotation [..., 3, 3]`` and ``translation [..., 3]``."""
    batch = rotation.shape[:-2]
    out = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def colmap_to_c2w(qvec_wxyz: Tensor, tvec: Tensor) -> Tensor:
    """COLMAP ``cam_from_world`` as quaternion ``[..., 4]`` (w, x, y, z) + ``tvec [..., 3]`` -> OpenCV ``c2w``.

    COLMAP already uses OpenCV camera axes, so only the direction of the transform changes.
    """
    if qvec_wxyz.shape[-1] != 4 or tvec.shape[-1] != 3:
        raise InputError(f"COLMAP pose needs qvec [...,4] and tvec [...,3], got {tuple(qvec_wxyz.shape)} and "
                         f"{tuple(tvec.shape)}")
    w2c = make_transform(quaternion_to_rotation_matrix(qvec_wxyz), tvec)
    return rigid_inverse(w2c)


def c2w_to_colmap(c2w: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV ``c2w [..., 4, 4]`` -> COLMAP ``(qvec_wxyz [..., 4], tvec [..., 3])`` with ``qw >= 0``."""
    w2c = rigid_inverse(c2w)
    qvec = rotation_matrix_to_quaternion(w2c[..., :3, :3].contiguous())
    qvec = torch.where(qvec[..., :1] < 0, -qvec, qvec)  # q and -q are one rotation: pick the canonical sign
    return qvec, w2c[..., :3, 3]


def rigid3d_to_c2w(cam_from_world) -> Tensor:
    """A ``pycolmap.Rigid3d`` (world-to-camera) -> OpenCV ``c2w [4, 4]`` in float64."""
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, :] = torch.as_tensor(cam_from_world.matrix(), dtype=torch.float64)
    return rigid_inverse(w2c)


def c2w_to_rigid3d(c2w: Tensor):
    """OpenCV ``c2w [4, 4]`` -> ``pycolmap.Rigid3d`` (world-to-camera)."""
    import numpy as np
    import pycolmap

    qvec_wxyz, tvec = c2w_to_colmap(c2w.to(torch.float64))
    w, x, y, z = qvec_wxyz.tolist()
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([x, y, z, w])), np.asarray(tvec.tolist()))


def viser_to_c2w(wxyz: Tensor, position: Tensor) -> Tensor:
    """viser's camera, ``wxyz [..., 4]`` (the R of ``P_world = R p_camera + t``, OpenCV axes: +z looks, -y is up)
    and ``position [..., 3]`` (t), -> OpenCV ``c2w [..., 4, 4]``. The quaternion need not be unit length."""
    if wxyz.shape[-1] != 4 or position.shape[-1] != 3:
        raise InputError(f"a viser camera needs wxyz [...,4] and position [...,3], got {tuple(wxyz.shape)} and "
                         f"{tuple(position.shape)}")
    rotation = quaternion_to_rotation_matrix(wxyz / wxyz.norm(dim=-1, keepdim=True))
    return make_transform(rotation, position.to(rotation.dtype))


def c2w_to_viser(c2w: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV ``c2w [..., 4, 4]`` -> viser's ``(wxyz [..., 4] with w >= 0, position [..., 3])``."""
    wxyz = rotation_matrix_to_quaternion(c2w[..., :3, :3].contiguous())
    wxyz = torch.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return wxyz, c2w[..., :3, 3].clone()


def pinhole_from_fov(fov_y: float, aspect: float, width: int) -> tuple[float, float, float, float, int, int]:
    """A centred pinhole of ``width`` pixels with vertical field of view ``fov_y`` (radians) and ``aspect`` (width /
    height) -> ``(fx, fy, cx, cy, width, height)`` with square pixels; what a browser's camera shows."""
    if not 0 < fov_y < torch.pi or not aspect > 0 or width < 1:
        raise InputError(f"need 0 < fov < pi, aspect > 0 and width >= 1, got {fov_y}, {aspect}, {width}")
    height = max(1, round(width / aspect))
    focal = height / (2.0 * float(torch.tan(torch.tensor(fov_y / 2.0, dtype=torch.float64))))
    return focal, focal, width / 2.0, height / 2.0, int(width), int(height)


def vertical_fov(fy: float, height: int) -> float:
    """The vertical field of view (radians) of a pinhole with focal ``fy`` over ``height`` pixels."""
    return 2.0 * float(torch.atan(torch.tensor(height / (2.0 * fy), dtype=torch.float64)))
