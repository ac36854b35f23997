"""Camera paths look at their centre at the right radius; Sim(3) alignment recovers known transforms."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import random_c2w
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from geometry import (
    InputError,
    OrbitSpec,
    absolute_trajectory_error,
    angular_steps_deg,
    arc,
    captured_arc_deg,
    check_rigid,
    look_at,
    orbit,
    orbit_from_cameras,
    orbit_through,
    rotation_error_deg,
    spiral,
    umeyama,
)


def test_orbit_cameras_look_at_the_centre_from_the_requested_radius():
    spec = OrbitSpec(center=torch.tensor([1.0, -2.0, 0.5]), radius=3.0, up=torch.tensor([0.0, 0.0, 1.0]),
                     elevation_deg=20.0)
    c2w = orbit(spec, 36)
    check_rigid(c2w)
    offsets = spec.center - c2w[:, :3, 3]
    torch.testing.assert_close(offsets.norm(dim=-1), torch.full((36,), 3.0))
    torch.testing.assert_close(c2w[:, :3, 2], offsets / 3.0)  # OpenCV +z points at the centre
    elevation = torch.rad2deg(torch.asin(-offsets[:, 2] / 3.0))
    torch.testing.assert_close(elevation, torch.full((36,), 20.0), atol=1e-4, rtol=0)
    # image "up" (-y) has a positive component along world up: the video is not upside down
    assert (-c2w[:, 2, 1] > 0).all()


def test_spiral_moves_elevation_between_its_limits():
    spec = OrbitSpec(torch.zeros(3), 2.0, torch.tensor([0.0, 1.0, 0.0]), 0.0)
    c2w = spiral(spec, 50, -10.0, 30.0, turns=2)
    heights = c2w[:, 1, 3] / 2.0
    elevation = torch.rad2deg(torch.asin(heights))
    assert elevation[0] == pytest.approx(-10.0, abs=1e-4) and elevation.max() < 30.0 and elevation[-1] > 29.0


def test_orbit_derived_from_training_cameras_recovers_centre_radius_up():
    up = torch.nn.functional.normalize(torch.tensor([0.1, 0.2, 1.0]), dim=0)
    truth = OrbitSpec(center=torch.tensor([0.3, 0.1, -0.4]), radius=4.0, up=up, elevation_deg=30.0)
    derived = orbit_from_cameras(orbit(truth, 40, start_azimuth_deg=13.0))
    torch.testing.assert_close(derived.center, truth.center, atol=1e-4, rtol=0)
    torch.testing.assert_close(derived.up, truth.up, atol=0.1, rtol=0)  # mean camera up leans to the centre
    assert derived.radius == pytest.approx(4.0, rel=1e-4)
    assert derived.elevation_deg == pytest.approx(30.0, abs=6.0)


def _azimuths_deg(c2w: torch.Tensor, spec: OrbitSpec) -> torch.Tensor:
    """Azimuths of the cameras around ``spec``'s centre, measured from the orbit's start (a full orbit's camera 0)."""
    up = spec.up.double()

    def flat(points: torch.Tensor) -> torch.Tensor:  # offsets from the centre, in the plane orthogonal to up
        offsets = points.double() - spec.center.double()
        return offsets - (offsets @ up)[..., None] * up

    start, quarter = flat(orbit(spec, 1)[0, :3, 3]), flat(orbit(spec, 4)[1, :3, 3])  # quarter: 90 degrees on
    offsets = flat(c2w[:, :3, 3])
    return torch.rad2deg(torch.atan2(offsets @ quarter, offsets @ start)) % 360


def test_a_one_sided_capture_gives_its_arc_and_the_pan_stays_inside_it():
    spec = OrbitSpec(center=torch.tensor([0.5, 0.0, -0.2]), radius=2.0, up=torch.tensor([0.0, 0.0, 1.0]),
                     elevation_deg=15.0)
    captured = orbit(spec, 360)[340:360].clone()  # azimuths 340..359: an arc of 19 degrees across zero
    start, span = captured_arc_deg(captured, spec)
    assert start == pytest.approx(340.0, abs=1e-3) and span == pytest.approx(19.0, abs=1e-3)
    pan = arc(spec, 24, start, span)
    check_rigid(pan)
    azimuths = (_azimuths_deg(pan, spec) - 340.0) % 360
    assert azimuths.max() <= 19.0 + 1e-3 and azimuths[0] == pytest.approx(0.0, abs=1e-3)
    assert float(azimuths[12]) == pytest.approx(19.0, abs=1e-3)  # halfway: the far end, then back
    torch.testing.assert_close((pan[:, :3, 3] - spec.center).norm(dim=-1), torch.full((24,), 2.0))
    assert captured_arc_deg(orbit(spec, 36), spec) is None  # cameras all round: a full circle


def test_orbit_videos_pan_over_a_one_sided_capture_unless_asked_for_the_full_circle():
    from types import SimpleNamespace

    from geometry import Cameras
    from pipeline.render import OrbitConfig, orbit_cameras

    spec = OrbitSpec(center=torch.zeros(3), radius=3.0, up=torch.tensor([0.0, 0.0, 1.0]), elevation_deg=10.0)
    c2w = orbit(spec, 360)[:60]  # 60 degrees of a circle
    cameras = Cameras.from_params(50.0, 50.0, 16.0, 12.0, 32, 24, c2w)
    loaded = SimpleNamespace(dataset=SimpleNamespace(split=lambda name: SimpleNamespace(cameras=cameras)))
    pan = orbit_cameras(loaded, OrbitConfig(frames=20))
    assert float(_azimuths_deg(pan.c2w, spec).max()) <= 59.0 + 1e-2
    circle = orbit_cameras(loaded, OrbitConfig(frames=20, full_circle=True))
    assert float(_azimuths_deg(circle.c2w, spec).max()) > 300.0


def test_look_at_refuses_up_parallel_to_view():
    with pytest.raises(InputError, match="parallel"):
        look_at(torch.tensor([0.0, 0.0, 5.0]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))


def test_umeyama_recovers_known_similarity_and_ate_is_zero():
    g = torch.Generator().manual_seed(0)
    source = torch.randn(30, 3, generator=g, dtype=torch.float64)
    rotation = axis_angle_to_rotation_matrix(torch.tensor([[0.3, -1.2, 0.5]], dtype=torch.float64))[0]
    translation = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    target = 2.5 * source @ rotation.T + translation
    sim = umeyama(source, target)
    assert sim.scale == pytest.approx(2.5, rel=1e-10)
    torch.testing.assert_close(sim.rotation, rotation)
    torch.testing.assert_close(sim.translation, translation)
    assert absolute_trajectory_error(source, target) < 1e-10
    assert absolute_trajectory_error(source, target, align=False) > 1.0


def test_aligned_cameras_have_zero_rotation_error():
    g = torch.Generator().manual_seed(3)
    c2w = random_c2w(12, g)
    rotation = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.7, 0.1]], dtype=torch.float64))[0]
    moved = c2w.clone()
    moved[:, :3, :3] = rotation @ c2w[:, :3, :3]
    moved[:, :3, 3] = 0.5 * c2w[:, :3, 3] @ rotation.T + 1.0
    sim = umeyama(moved[:, :3, 3], c2w[:, :3, 3])
    aligned = sim.apply_c2w(moved)
    assert rotation_error_deg(aligned[:, :3, :3], c2w[:, :3, :3]).max() < 1e-6


def test_rotation_error_of_a_known_small_rotation():
    small = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.0, math.radians(0.01)]], dtype=torch.float64))
    assert float(rotation_error_deg(torch.eye(3, dtype=torch.float64)[None], small)) == pytest.approx(0.01, rel=1e-6)


def test_alignment_refuses_too_few_points():
    with pytest.raises(InputError, match="at least 3"):
        umeyama(torch.zeros(2, 3), torch.zeros(2, 3))


def test_angular_steps_of_an_orbit_are_its_azimuth_spacing():
    spec = OrbitSpec(torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64), 3.0,
                     torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 0.0)
    steps = angular_steps_deg(orbit(spec, 36), spec.center)  # an equatorial orbit: 10 degrees a frame
    assert torch.allclose(steps, torch.full((35,), 10.0, dtype=torch.float64), atol=1e-6)
    teleporting = orbit(spec, 36)[torch.tensor([0, 18, 1, 19])]  # jumps to the far side and back
    assert torch.allclose(angular_steps_deg(teleporting, spec.center),
                          torch.tensor([180.0, 170.0, 180.0], dtype=torch.float64), atol=1e-4)


def test_an_orbit_through_a_camera_starts_at_it():
    c2w = torch.stack([torch.eye(4, dtype=torch.float64)] * 2)
    c2w[0, :3, 3], c2w[1, :3, 3] = torch.tensor([0.0, -4.0, 0.0]), torch.tensor([4.0, 0.0, 0.0])
    spec = orbit_from_cameras(c2w)
    position = spec.center.double() + torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
    through, azimuth = orbit_through(spec, position)
    torch.testing.assert_close(orbit(through, 7, azimuth)[0, :3, 3].double(), position, atol=1e-6, rtol=0)
    assert through.radius == pytest.approx(math.sqrt(1 + 4 + 0.25))
    with pytest.raises(InputError, match="centre"):
        orbit_through(spec, spec.center)
