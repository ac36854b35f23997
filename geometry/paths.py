"""Camera paths for novel-view videos: look-at cameras on an orbit, a spiral or a pan over an arc around a centre.

All cameras are OpenCV ``c2w [N, 4, 4]``: the camera's +z looks at the centre and its -y points along
``up`` as far as the viewing direction allows. :func:`orbit_from_cameras` derives centre, radius, up and
elevation from a set of (roughly inward-facing) training cameras.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from geometry.conventions import make_transform
from geometry.errors import InputError


def _normalize(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def look_at(eye: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """OpenCV ``c2w [..., 4, 4]`` of cameras at ``eye [..., 3]`` looking at ``target [..., 3]``."""
    forward = target - eye
    if (forward.norm(dim=-1) < 1e-9).any():
        raise InputError("a look-at camera cannot sit on its target")
    forward = _normalize(forward)
    right = torch.linalg.cross(forward, up.expand_as(forward), dim=-1)
    if (right.norm(dim=-1) < 1e-6).any():
        raise InputError("the up vector is parallel to the viewing direction; choose another up or elevation")
    right = _normalize(right)
    down = torch.linalg.cross(forward, right, dim=-1)  # completes the right-handed frame x, y, z
    return make_transform(torch.stack([right, down, forward], dim=-1), eye)


def _basis(up: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Two unit vectors spanning the plane orthogonal to ``up``, and ``up`` normalised."""
    up = _normalize(up)
    helper = up.new_tensor([1.0, 0.0, 0.0]) if abs(float(up[0])) < 0.9 else up.new_tensor([0.0, 1.0, 0.0])
    a = _normalize(torch.linalg.cross(up, helper, dim=-1))
    b = torch.linalg.cross(up, a, dim=-1)
    return a, b, up


@dataclass(frozen=True)
class OrbitSpec:
    center: Tensor  # [3]
    radius: float
    up: Tensor  # [3] unit
    elevation_deg: float


def orbit(spec: OrbitSpec, num_frames: int, start_azimuth_deg: float = 0.0) -> Tensor:
    """``num_frames`` cameras ``[N, 4, 4]`` evenly spaced on a full circle at fixed elevation."""
    return spiral(spec, num_frames, spec.elevation_deg, spec.elevation_deg, turns=1.0, start_azimuth_deg=start_azimuth_deg)


def spiral(
    spec: OrbitSpec,
    num_frames: int,
    elevation_start_deg: float,
    elevation_end_deg: float,
    turns: float = 2.0,
    start_azimuth_deg: float = 0.0,
) -> Tensor:
    """Cameras ``[N, 4, 4]`` circling ``turns`` times while the elevation moves from start to end."""
    steps = _steps(spec, num_frames)
    azimuth = math.radians(start_azimuth_deg) + 2 * math.pi * turns * steps
    elevation = torch.deg2rad(elevation_start_deg + (elevation_end_deg - elevation_start_deg) * steps)
    return _ring(spec, azimuth, elevation)


def arc(spec: OrbitSpec, num_frames: int, start_azimuth_deg: float, span_deg: float) -> Tensor:
    """Cameras ``[N, 4, 4]`` at the orbit's elevation that pan from ``start_azimuth_deg`` over ``span_deg`` and
    back (eased at both ends): the orbit of a capture that saw the scene from one side only."""
    steps = _steps(spec, num_frames)
    azimuth = torch.deg2rad(start_azimuth_deg + span_deg * (1 - torch.cos(2 * math.pi * steps)) / 2)
    return _ring(spec, azimuth, torch.full_like(azimuth, math.radians(spec.elevation_deg)))


def captured_arc_deg(c2w: Tensor, spec: OrbitSpec, min_gap_deg: float = 90.0) -> tuple[float, float] | None:
    """``(start, span)`` in degrees of the azimuths around ``spec``'s centre and up (the basis :func:`orbit`
    uses) that cameras ``c2w [N, 4, 4]`` cover, or None when they go round it (no gap of ``min_gap_deg``)."""
    a, b, _ = _basis(spec.up.double())
    offsets = c2w[:, :3, 3].double() - spec.center.double()
    azimuths = (torch.rad2deg(torch.atan2(offsets @ b, offsets @ a)) % 360).sort().values
    gaps = torch.diff(torch.cat([azimuths, azimuths[:1] + 360]))
    widest = int(gaps.argmax())
    if float(gaps[widest]) < min_gap_deg:
        return None
    return float(azimuths[(widest + 1) % len(azimuths)]), 360.0 - float(gaps[widest])


def orbit_through(spec: OrbitSpec, position: Tensor) -> tuple[OrbitSpec, float]:
    """The orbit around ``spec``'s centre and up that passes through ``position [3]`` (its radius and elevation),
    and the azimuth (degrees, in :func:`orbit`'s basis) where it does: ``orbit(through, n, azimuth)[0]`` sits at
    ``position``."""
    a, b, up = _basis(spec.up.double())
    offset = position.double() - spec.center.double()
    radius = float(offset.norm())
    if radius < 1e-9:
        raise InputError("an orbit cannot pass through its own centre; move the camera away from it")
    elevation = math.degrees(math.asin(max(-1.0, min(1.0, float(offset @ up) / radius))))
    azimuth = math.degrees(math.atan2(float(offset @ b), float(offset @ a)))
    return OrbitSpec(spec.center, radius, spec.up, elevation), azimuth


def _steps(spec: OrbitSpec, num_frames: int) -> Tensor:
    if num_frames < 1:
        raise InputError(f"a camera path needs at least 1 frame, got {num_frames}")
    if not spec.radius > 0:
        raise InputError(f"orbit radius must be positive, got {spec.radius}")
    return torch.arange(num_frames, dtype=torch.float64) / num_frames


def _ring(spec: OrbitSpec, azimuth: Tensor, elevation: Tensor) -> Tensor:
    """Look-at cameras ``[N, 4, 4]`` at ``spec.radius`` from the centre, at ``azimuth`` and ``elevation [N]``
    (radians)."""
    a, b, up = _basis(spec.up.double())
    offsets = (torch.cos(elevation)[:, None] * (torch.cos(azimuth)[:, None] * a + torch.sin(azimuth)[:, None] * b)
               + torch.sin(elevation)[:, None] * up)
    center = spec.center.double()
    eyes = center + spec.radius * offsets
    return look_at(eyes, center.expand_as(eyes), up).to(spec.center.dtype)


def closest_point_to_axes(origins: Tensor, directions: Tensor) -> Tensor:
    """Least-squares point ``[3]`` nearest to the lines ``origins [N, 3] + s directions [N, 3]``."""
    d = _normalize(directions.double())
    projector = torch.eye(3, dtype=torch.float64) - d[:, :, None] * d[:, None, :]  # [N, 3, 3]
    A = projector.sum(0)
    b = (projector @ origins.double()[:, :, None]).sum(0)
    return torch.linalg.solve(A, b)[:, 0]


def orbit_from_cameras(c2w: Tensor) -> OrbitSpec:
    """Centre, radius, up and mean elevation of an orbit that matches training cameras ``c2w [N, 4, 4]``.

    Up is the mean of the cameras' up vectors (-y in OpenCV); the centre is the point closest to all optical
    axes (where inward-facing cameras look), falling back to the cameras' mean position when the axes are
    near-parallel (e.g. a forward-facing capture).
    """
    if c2w.shape[0] < 2:
        raise InputError("deriving an orbit needs at least 2 training cameras")
    c2w = c2w.double()
    positions, forward = c2w[:, :3, 3], c2w[:, :3, 2]
    up = _normalize(-c2w[:, :3, 1].mean(0))
    d = _normalize(forward)
    projector = torch.eye(3, dtype=torch.float64) - d[:, :, None] * d[:, None, :]
    eigenvalues = torch.linalg.eigvalsh(projector.sum(0))
    if eigenvalues[0] / eigenvalues[-1] > 1e-3:
        center = closest_point_to_axes(positions, forward)
    else:
        center = positions.mean(0)
    offsets = positions - center
    distances = offsets.norm(dim=-1)
    elevation = torch.rad2deg(torch.asin((offsets @ up / distances).clamp(-1, 1))).mean()
    return OrbitSpec(center=center.float(), radius=float(distances.mean()), up=up.float(), elevation_deg=float(elevation))


def angular_steps_deg(c2w: Tensor, center: Tensor) -> Tensor:
    """Angle ``[N-1]`` (degrees) between consecutive cameras ``c2w [N, 4, 4]`` as seen from ``center [3]``.

    In time order it measures how much new parallax each frame brings of a subject at ``center``: large for the
    "teleporting" cameras of the D-NeRF / HyperNeRF captures, small for a real handheld video (DyCheck, Gao et
    al. 2022, whose effective multi-view factor is this angle relative to the subject's own motion)."""
    rays = _normalize(c2w[:, :3, 3] - center.to(c2w))
    cosine = (rays[1:] * rays[:-1]).sum(-1).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cosine))
