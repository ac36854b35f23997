"""Ray generation agrees with kornia's projection, hits the optical axis, and is symmetric."""

from __future__ import annotations

import pytest
import torch
from conftest import random_cameras

from geometry import Cameras, InputError, image_rays, pixel_grid, rays_from_pixels, sample_patches, sample_pixels


def _point_to_ray_distance(points, origins, directions):
    d = torch.nn.functional.normalize(directions, dim=-1)
    v = points - origins
    return (v - (v * d).sum(-1, keepdim=True) * d).norm(dim=-1)


@pytest.mark.parametrize("distortion", [False, True])
def test_point_projected_by_kornia_lies_on_the_ray_of_its_pixel(distortion):
    cameras = random_cameras(8, seed=1, distortion=distortion)
    g = torch.Generator().manual_seed(2)
    # random points in front of each camera: camera-space z in [1, 5], then into world space
    cam_points = torch.randn(8, 50, 3, generator=g, dtype=torch.float64) * 0.3
    cam_points[..., 2] = 1 + 4 * torch.rand(8, 50, generator=g, dtype=torch.float64)
    world = (cameras.c2w[:, None, :3, :3] @ cam_points[..., None])[..., 0] + cameras.c2w[:, None, :3, 3]
    pixels = cameras.project(world)  # kornia's PinholeCamera.project (+ kornia distort_points)
    indices = torch.arange(8).repeat_interleave(50)
    rays = rays_from_pixels(cameras, indices, pixels.reshape(-1, 2), near=0.1, far=10.0)
    distance = _point_to_ray_distance(world.reshape(-1, 3), rays.origins, rays.directions)
    assert distance.max() < 1e-5


def test_ray_direction_has_unit_camera_z_so_t_is_depth():
    cameras = random_cameras(3, seed=3)
    rays = image_rays(cameras, 1, near=0.5, far=4.0)
    z_cam = rays.directions @ cameras.c2w[1, :3, 2]  # component along the camera's optical axis
    torch.testing.assert_close(z_cam, torch.ones_like(z_cam))
    torch.testing.assert_close(rays.viewdirs.norm(dim=-1), torch.ones(rays.shape, dtype=torch.float64))


def test_ray_through_principal_point_is_the_optical_axis():
    cameras = random_cameras(4, seed=4)
    pixels = cameras.K[:, :2, 2]  # (cx, cy) in continuous pixel coordinates
    rays = rays_from_pixels(cameras, torch.arange(4), pixels, near=0.1, far=1.0)
    torch.testing.assert_close(rays.viewdirs, cameras.c2w[:, :3, 2])
    torch.testing.assert_close(rays.origins, cameras.centers)


def test_rays_of_a_4x4_image_are_symmetric_about_the_axis():
    c2w = torch.eye(4, dtype=torch.float64)
    # principal point at the image centre (2, 2): pixel centres 0.5..3.5 are symmetric about it
    cameras = Cameras.from_params(10.0, 12.0, 2.0, 2.0, 4, 4, c2w)
    d = image_rays(cameras, 0, near=0.1, far=1.0).directions  # [4, 4, 3], camera = world here
    torch.testing.assert_close(d[:, :, 0], -d.flip(1)[:, :, 0])
    torch.testing.assert_close(d[:, :, 1], -d.flip(0)[:, :, 1])
    # hand check of the top-left pixel: ((0.5 - 2) / 10, (0.5 - 2) / 12, 1)
    torch.testing.assert_close(d[0, 0], torch.tensor([-0.15, -0.125, 1.0], dtype=torch.float64))


def test_pixel_grid_has_x_along_width_and_y_along_height():
    grid = pixel_grid(2, 3)
    assert grid.shape == (2, 3, 2)
    assert grid[1, 2].tolist() == [2.0, 1.0]  # row 1, column 2 -> (x=2, y=1)


def test_batch_rays_equal_full_image_rays_at_the_same_pixels():
    cameras = random_cameras(5, seed=5, distortion=True)
    g = torch.Generator().manual_seed(0)
    indices, pix = sample_pixels(cameras, 300, generator=g)
    batch = rays_from_pixels(cameras, indices, pix.double() + 0.5, near=0.1, far=2.0)
    for k in range(0, 300, 37):
        full = image_rays(cameras, int(indices[k]), near=0.1, far=2.0)
        x, y = pix[k].tolist()
        torch.testing.assert_close(batch.directions[k], full.directions[y, x])


def test_sample_pixels_stays_inside_images_of_different_sizes():
    c2w = torch.eye(4).repeat(2, 1, 1)
    cameras = Cameras.from_params(50.0, 50.0, [5.0, 20.0], [3.0, 10.0], [10, 40], [6, 20], c2w)
    indices, pix = sample_pixels(cameras, 5000, generator=torch.Generator().manual_seed(0))
    assert (pix[:, 0] < cameras.width[indices]).all() and (pix[:, 1] < cameras.height[indices]).all()
    # pixels are drawn uniformly over all 60 + 800 pixels: camera 1 gets ~800/860 of them
    assert abs(float((indices == 1).float().mean()) - 800 / 860) < 0.02


def test_sample_patches_are_whole_squares_inside_their_image():
    """Images of 10x6 and 40x20, 3x3 patches: each patch's nine pixels are one image's, consecutive and row by row,
    the square inside the image; corners are uniform over the places a patch fits (8x4 and 38x18)."""
    c2w = torch.eye(4).repeat(2, 1, 1)
    cameras = Cameras.from_params(50.0, 50.0, [5.0, 20.0], [3.0, 10.0], [10, 40], [6, 20], c2w)
    indices, pix = sample_patches(cameras, 4000, 3, generator=torch.Generator().manual_seed(0))
    assert indices.shape == (4000 * 9,) and pix.shape == (4000 * 9, 2)
    squares, images = pix.reshape(4000, 9, 2), indices.reshape(4000, 9)
    assert (images == images[:, :1]).all()
    offsets = squares - squares[:, :1]
    assert offsets[0].tolist() == [[x, y] for y in range(3) for x in range(3)]
    assert (offsets == offsets[:1]).all()
    assert (pix[:, 0] < cameras.width[indices]).all() and (pix[:, 1] < cameras.height[indices]).all()
    assert abs(float((images[:, 0] == 1).float().mean()) - 38 * 18 / (38 * 18 + 8 * 4)) < 0.02
    corners = squares[images[:, 0] == 0, 0]  # every place a patch fits in the small image is drawn
    assert {tuple(c) for c in corners.tolist()} == {(x, y) for x in range(8) for y in range(4)}
    with pytest.raises(InputError, match="does not fit"):
        sample_patches(cameras, 1, 7)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(fx=0.0), "focal"),
        (dict(fy=-3.0), "focal"),
        (dict(width=0), "image size"),
        (dict(height=10.5), "image size"),
    ],
)
def test_bad_camera_parameters_are_refused_with_a_clear_error(kwargs, message):
    params = dict(fx=10.0, fy=10.0, cx=5.0, cy=5.0, width=10, height=10, c2w=torch.eye(4))
    params.update(kwargs)
    with pytest.raises(InputError, match=message):
        Cameras.from_params(**params)


def test_non_rigid_c2w_is_refused():
    scaled = torch.eye(4)
    scaled[:3, :3] *= 2.0
    with pytest.raises(InputError, match="not a rigid transform"):
        Cameras.from_params(10.0, 10.0, 5.0, 5.0, 10, 10, scaled)
    mirrored = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(InputError, match="not a rigid transform"):
        Cameras.from_params(10.0, 10.0, 5.0, 5.0, 10, 10, mirrored)


def test_near_not_below_far_is_refused():
    cameras = random_cameras(1)
    with pytest.raises(InputError, match="near < far"):
        image_rays(cameras, 0, near=2.0, far=2.0)


def test_times_outside_unit_interval_are_refused():
    cameras = random_cameras(1)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        image_rays(cameras, 0, near=0.1, far=1.0, time=1.5)


def test_scaled_cameras_keep_rays_through_the_same_scene_points():
    cameras = random_cameras(1, seed=7)
    half = cameras.scaled(0.5)
    # continuous coordinate (x, y) in the full image is (x/2, y/2) in the half-size image
    p = torch.tensor([[10.0, 7.0]], dtype=torch.float64)
    full = rays_from_pixels(cameras, torch.tensor([0]), p, 0.1, 1.0)
    small = rays_from_pixels(half, torch.tensor([0]), p / 2, 0.1, 1.0)
    torch.testing.assert_close(full.directions, small.directions)
