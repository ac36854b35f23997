"""Convention converters round-trip and agree with hand-built examples and with pycolmap."""

from __future__ import annotations

import math

import pycolmap
import pytest
import torch
from conftest import random_c2w

from geometry import (
    InputError,
    c2w_to_colmap,
    c2w_to_rigid3d,
    c2w_to_viser,
    colmap_to_c2w,
    opencv_to_opengl_c2w,
    opengl_to_opencv_c2w,
    pinhole_from_fov,
    rigid3d_to_c2w,
    vertical_fov,
    viser_to_c2w,
)


def test_opengl_opencv_round_trip():
    c2w = random_c2w(10, torch.Generator().manual_seed(0))
    torch.testing.assert_close(opengl_to_opencv_c2w(opencv_to_opengl_c2w(c2w)), c2w)


def test_opengl_camera_looking_down_minus_z_is_opencv_camera_looking_down_minus_z():
    # Hand-built: an OpenGL camera with identity rotation looks along world -z with +y up. In OpenCV axes the
    # same camera has x = world x, y (down) = world -y, z (forward) = world -z.
    gl = torch.eye(4)
    gl[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    cv = opengl_to_opencv_c2w(gl)
    expected = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
    expected[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    torch.testing.assert_close(cv, expected)


def test_colmap_round_trip():
    c2w = random_c2w(10, torch.Generator().manual_seed(1))
    qvec, tvec = c2w_to_colmap(c2w)
    torch.testing.assert_close(colmap_to_c2w(qvec, tvec), c2w)
    assert (qvec[:, 0] >= 0).all()


def test_colmap_hand_built_example():
    # A camera at world (0, 0, -5) rotated 90 deg about world z. cam_from_world rotation R = Rz(90)^T and
    # t = -R @ centre. Quaternion of Rz(-90) in (w, x, y, z) is (cos 45, 0, 0, -sin 45).
    q = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, -math.sin(math.pi / 4)], dtype=torch.float64)
    R = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)  # Rz(-90)
    centre = torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64)
    t = -R @ centre
    c2w = colmap_to_c2w(q, t)
    torch.testing.assert_close(c2w[:3, :3], R.T)
    torch.testing.assert_close(c2w[:3, 3], centre)


def test_pycolmap_rigid3d_round_trip_and_agreement():
    c2w = random_c2w(1, torch.Generator().manual_seed(2))[0]
    rigid = c2w_to_rigid3d(c2w)
    torch.testing.assert_close(rigid3d_to_c2w(rigid), c2w)
    # pycolmap's own notion of the camera centre agrees with c2w's translation
    centre = torch.as_tensor(rigid.tgt_origin_in_src(), dtype=torch.float64)
    torch.testing.assert_close(centre, c2w[:3, 3])
    # pycolmap stores (x, y, z, w); our converter speaks (w, x, y, z)
    qvec, _ = c2w_to_colmap(c2w)
    xyzw = torch.as_tensor(rigid.rotation.quat, dtype=torch.float64)
    assert torch.allclose(xyzw[[3, 0, 1, 2]], qvec) or torch.allclose(-xyzw[[3, 0, 1, 2]], qvec)


def test_pycolmap_identity_is_identity():
    torch.testing.assert_close(rigid3d_to_c2w(pycolmap.Rigid3d()), torch.eye(4, dtype=torch.float64))


def test_viser_camera_round_trip_and_axes():
    c2w = random_c2w(16, torch.Generator().manual_seed(3))
    wxyz, position = c2w_to_viser(c2w)
    assert (wxyz[:, 0] >= 0).all()
    torch.testing.assert_close(viser_to_c2w(wxyz, position), c2w, atol=1e-9, rtol=0)
    torch.testing.assert_close(viser_to_c2w(-3 * wxyz, position), c2w, atol=1e-9, rtol=0)  # sign and scale free
    # viser's convention is OpenCV's: the camera looks along its +z, and -y is up. A camera at (0, 0, 5)
    # looking at the origin with +z world up, built by our look_at, has viser's look direction -z_world
    from geometry import look_at

    pose = look_at(torch.tensor([0.0, 0.0, 5.0]), torch.zeros(3), torch.tensor([0.0, 1.0, 0.0])).double()
    wxyz, position = c2w_to_viser(pose)
    rotation = viser_to_c2w(wxyz, position)[:3, :3]
    torch.testing.assert_close(rotation[:, 2], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(-rotation[:, 1], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))


def test_a_browser_camera_is_a_centred_pinhole_of_its_vertical_field_of_view():
    fx, fy, cx, cy, width, height = pinhole_from_fov(math.pi / 2, 4 / 3, 64)
    assert (width, height) == (64, 48) and (cx, cy) == (32.0, 24.0)
    assert fx == fy == pytest.approx(24.0)  # tan(45 deg) = 1: half the height
    assert vertical_fov(fy, height) == pytest.approx(math.pi / 2)
    for bad in ((0.0, 1.0, 10), (math.pi / 3, -1.0, 10), (math.pi / 3, 1.0, 0)):
        with pytest.raises(InputError):
            pinhole_from_fov(*bad)
