"""Plane features (tri-planes and K-Planes' space-time planes) against a slow, by-hand bilinear reference."""

from __future__ import annotations

import torch

from models.planes import PLANE_AXES, TimePlanes, TriPlaneEncoding


def bilinear_reference(plane: torch.Tensor, u: float, v: float) -> torch.Tensor:
    """One point, by hand: ``plane [C, H, W]``, u along W and v along H in [-1, 1], corners aligned, border
    clamped."""
    _, height, width = plane.shape
    x = min(max((u + 1) / 2 * (width - 1), 0.0), width - 1.0)
    y = min(max((v + 1) / 2 * (height - 1), 0.0), height - 1.0)
    x0, y0 = min(int(x), width - 2), min(int(y), height - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * plane[:, y0, x0] + fx * (1 - fy) * plane[:, y0, x0 + 1]
            + (1 - fx) * fy * plane[:, y0 + 1, x0] + fx * fy * plane[:, y0 + 1, x0 + 1])


def test_tri_and_time_planes_multiply_bilinear_lookups_per_level():
    torch.manual_seed(0)
    space = TriPlaneEncoding((4, 7), channels=3).double()
    time = TimePlanes((4, 7), channels=3, time_resolution=5).double()
    with torch.no_grad():
        for planes in time.planes:
            planes.uniform_(0.5, 1.5)
    x = torch.rand(20, 3, dtype=torch.float64) * 2.2 - 1.1  # a few outside the box: clamped at the border
    t = torch.rand(20, 1, dtype=torch.float64) * 2 - 1
    got_space, got_time = space(x), time(x, t)
    for n in range(20):
        p = x[n].tolist()
        for level in range(2):
            expected = torch.ones(3, dtype=torch.float64)
            for k, (a, b) in enumerate(PLANE_AXES):
                expected = expected * bilinear_reference(space.planes[level][k], p[a], p[b])
            assert torch.allclose(got_space[n, 3 * level:3 * level + 3], expected, atol=1e-12)
            expected = torch.ones(3, dtype=torch.float64)
            for axis in range(3):
                expected = expected * bilinear_reference(time.planes[level][axis], p[axis], float(t[n]))
            assert torch.allclose(got_time[n, 3 * level:3 * level + 3], expected, atol=1e-12)


def test_time_plane_regularisers_are_zero_for_a_static_field_and_match_their_definitions():
    time = TimePlanes((4, 6), channels=2, time_resolution=5).double()
    with torch.no_grad():
        assert float(time.smoothness()) == 0.0 and float(time.staticness()) == 0.0  # initialised to 1: static
        time.planes[0][1, 0, 2, 3] += 0.5  # one bump in time, on the (y, t) plane of the first level
        # staticness: mean |plane - 1| per level, averaged over levels
        assert abs(float(time.staticness()) - 0.5 / time.planes[0].numel() / 2) < 1e-12
        # smoothness: the bump's second differences along time are 0.5 * (1, -2, 1), each in one window
        expected = 0.25 * (1 + 4 + 1) / (3 * 2 * 3 * 4) / 2
        assert abs(float(time.smoothness()) - expected) < 1e-12
    time.staticness().backward()
    gradient = time.planes[0].grad
    assert gradient[1, 0, 2, 3] > 0 and int((gradient != 0).sum()) == 1  # pulls only the bump back to 1
