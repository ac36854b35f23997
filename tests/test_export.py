"""3D export (pipeline.export): TSDF fusion and marching cubes recover analytic surfaces to a voxel, points
back-project onto the surface they were rendered from, frustums, the COLMAP frame, and the command end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from geometry import Cameras, image_rays, look_at
from models.rendering import RenderOutput
from pipeline.export import backproject, camera_lines, density_mesh, point_cloud, surface_depth, tsdf_mesh

CENTRE, RADIUS = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64), 0.5


def _ring_cameras(n: int = 12, size: int = 48, distance: float = 2.0) -> Cameras:
    angles = torch.linspace(0, 2 * math.pi, n + 1, dtype=torch.float64)[:-1]
    eyes = torch.stack([distance * angles.cos(), distance * angles.sin(), 0.8 * torch.sin(2 * angles)], -1) + CENTRE
    c2w = look_at(eyes, CENTRE.expand(n, 3), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(n, 3))
    return Cameras.from_params(40.0, 40.0, size / 2, size / 2, size, size, c2w)


def _sphere_depth(cameras: Cameras, i: int) -> torch.Tensor:
    """Exact z-depth ``[H, W]`` of the sphere seen by camera ``i`` (0 where a ray misses it)."""
    rays = image_rays(cameras, i, 0.0, 10.0)
    oc = rays.origins - CENTRE
    a = (rays.directions ** 2).sum(-1)
    b = 2 * (oc * rays.directions).sum(-1)
    disc = b * b - 4 * a * ((oc * oc).sum(-1) - RADIUS ** 2)
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)  # directions have camera-z 1: t is the z-depth
    return torch.where(disc > 0, t, torch.zeros_like(t))


def test_tsdf_fusion_recovers_an_analytic_sphere_to_a_voxel():
    cameras = _ring_cameras()
    voxel = 0.02
    frames = [(_sphere_depth(cameras, i).numpy(), np.full((48, 48, 3), 0.5, np.float32), cameras.K[i].numpy(),
               cameras.c2w[i].numpy()) for i in range(len(cameras))]
    mesh = tsdf_mesh(frames, voxel, depth_max=5.0)
    vertices = torch.from_numpy(np.asarray(mesh.vertices))
    assert len(vertices) > 500
    radial = ((vertices - CENTRE).norm(dim=-1) - RADIUS).abs()
    assert float(radial.mean()) < voxel and float(radial.max()) < 3 * voxel
    assert np.allclose(np.asarray(mesh.vertex_colors), 0.5, atol=1e-3)


def test_marching_cubes_of_a_density_recovers_the_sphere_in_the_right_axes():
    """A density of 100 inside the (off-centre) sphere and 0 outside, level 50: vertices at the radius to half
    a voxel, in a box that is not a cube, so a swapped axis would show; colours from the colour function."""
    aabb = torch.tensor([[-0.6, -0.7, -0.5], [0.9, 0.6, 1.0]])
    density = lambda p: 100 * torch.sigmoid((RADIUS - (p.double() - CENTRE).norm(dim=-1)) / 0.005)  # noqa: E731
    colour = lambda p, n: (n.abs())  # noqa: E731
    mesh = density_mesh(density, colour, aabb, 96, 50.0)
    vertices = torch.from_numpy(np.asarray(mesh.vertices))
    spacing = float((aabb[1] - aabb[0]).max()) / 95
    radial = ((vertices - CENTRE).norm(dim=-1) - RADIUS).abs()
    assert len(vertices) > 500 and float(radial.max()) < 0.5 * spacing
    assert torch.allclose(vertices.mean(dim=0), CENTRE, atol=0.01)
    radial_directions = torch.nn.functional.normalize(vertices - CENTRE, dim=-1)
    normals = torch.from_numpy(np.asarray(mesh.vertex_normals))
    assert float((normals * radial_directions).sum(-1).abs().mean()) > 0.98  # the colour function saw the normals
    assert np.allclose(np.asarray(mesh.vertex_colors), normals.abs().numpy(), atol=1e-6)


def test_backprojected_points_lie_on_the_surface_they_were_rendered_from():
    cameras = _ring_cameras(4)
    depth = _sphere_depth(cameras, 1)[..., None].float()
    opacity = (depth > 0).float() * 0.8  # the expected depth is depth / opacity: render it as D = 0.8 z
    rendered = RenderOutput(torch.zeros(*depth.shape[:2], 3), depth * 0.8, opacity)
    z, keep = surface_depth(rendered, 0.5, "median")  # no median from this renderer: the expected depth
    points = backproject(z, keep, cameras.to(dtype=torch.float32), 1)
    assert int(keep.sum()) == int((depth[..., 0] > 0).sum()) > 100
    assert float(((points.double() - CENTRE).norm(dim=-1) - RADIUS).abs().max()) < 1e-4
    cloud, removed = point_cloud(points, torch.rand(len(points), 3), max_points=200, seed=0)
    assert len(cloud.points) + removed == 200 and cloud.has_normals()


def test_camera_frustums_one_per_camera():
    cameras = _ring_cameras(5)
    import open3d as o3d

    one = o3d.geometry.LineSet.create_camera_visualization(48, 48, cameras.K[0].numpy(), np.eye(4), 0.1)
    lines = camera_lines(cameras.to(dtype=torch.float32), 0.1)
    per = len(one.points)
    assert len(lines.lines) == 5 * len(one.lines) and len(lines.points) == 5 * per
    # each frustum's apex (open3d's first point) is its camera's centre
    apexes = np.asarray(lines.points)[::per]
    assert np.allclose(apexes, cameras.c2w[:, :3, 3].numpy(), atol=1e-5)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A few steps of decomp on the tiny synthetic video (ground truth static/ and masks/ beside it)."""
    from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset
    from pipeline.train import TrainConfig, train

    root = tmp_path_factory.mktemp("export")
    make_synthetic_dataset(SyntheticConfig(num_frames=8, width=32, height=24, supersample=1), root / "video",
                           show_progress=False)
    train(TrainConfig(data=str(root / "video"), model="decomp", steps=30, batch_rays=256, target_samples=2**12),
          root / "run", show_progress=False)
    return root


def test_export_writes_every_file_and_its_record(trained, tmp_path):
    import open3d as o3d

    from pipeline.export import ExportConfig, export

    out = tmp_path / "export"
    summary = export(trained / "run", out, ExportConfig(what=("mesh", "points", "dynamic", "cameras"), times=2,
                                                        voxels=32, opacity_threshold=0.1), show_progress=False)
    record = json.loads((out / "export.json").read_text())
    assert record["layer"] == "static" and record["files"]["dynamic"]["files"] == ["dynamic_t000.ply",
                                                                                   "dynamic_t001.ply"]
    assert summary["files"]["cameras"]["cameras"] == 7  # 8 frames, every 8th is test
    assert len(o3d.io.read_line_set(str(out / "cameras.ply")).lines) % 7 == 0
    points = o3d.io.read_point_cloud(str(out / "points.ply"))
    assert len(points.points) == record["files"]["points"]["points"]
    for name in record["files"]["dynamic"]["files"]:
        assert (out / name).is_file()
    assert (out / "mesh.ply").is_file() and record["seconds"]["total"] > 0


def test_eval_of_a_decomposition_scores_its_layers_or_says_why_not(trained, tmp_path):
    import shutil

    from pipeline.evaluate import evaluate

    metrics = evaluate(trained / "run", "test", show_progress=False)
    for key in ("mask_iou", "mask_f1", "static_psnr", "static_ssim"):
        assert isinstance(metrics[key], float), key
    assert (trained / "run" / "eval" / "test" / "frame_00007_static_rgb.png").is_file()
    assert (trained / "run" / "eval" / "test" / "frame_00007_mask.png").is_file()
    # the same run against a copy of its dataset without references: metrics skipped with the reason, no failure
    bare = tmp_path / "bare"
    shutil.copytree(trained / "video", bare)
    shutil.rmtree(bare / "masks")
    shutil.rmtree(bare / "static")
    config = json.loads((trained / "run" / "config.json").read_text())
    config["train"]["data"] = str(bare)
    shutil.copytree(trained / "run", tmp_path / "run")
    (tmp_path / "run" / "config.json").write_text(json.dumps(config))
    metrics = evaluate(tmp_path / "run", "test", show_progress=False)
    assert metrics["mask_iou"] is None and "no masks/" in metrics["skipped"]["mask"]
    assert metrics["static_psnr"] is None and "no static/" in metrics["skipped"]["static"]


def test_fusing_the_synthetic_videos_exact_depth_gives_a_mesh_within_one_percent_of_its_surfaces():
    """The Chamfer machinery the benchmark scores exported meshes with, on the generator's own depth: TSDF
    fusion of the exact static depth of a small video lies within 1 % of the scene's extent of its analytic
    surfaces (ground square and static spheres), and a mesh moved by 5 % is scored as far off."""
    from pipeline.data.synthetic import (
        SCENE_AABB,
        SyntheticConfig,
        render_synthetic_video,
        static_surface_distance,
        visible_static_points,
    )
    from pipeline.export import surface_chamfer

    video = render_synthetic_video(SyntheticConfig(num_frames=12, width=80, height=60, supersample=1), False)
    extent = max(hi - lo for lo, hi in zip(*SCENE_AABB))
    frames = []
    for i in range(len(video.frames)):
        depth = np.where(np.isfinite(video.depth[i]) & ~video.masks[i], video.depth[i], 0.0)
        frames.append((depth, video.frames[i] / 255.0, video.cameras.K[i].numpy(), video.cameras.c2w[i].numpy()))
    mesh = tsdf_mesh(frames, extent / 256, depth_max=20.0)
    truth = visible_static_points(video, every=3)
    score = surface_chamfer(mesh, truth, static_surface_distance, samples=50_000)
    assert score["chamfer"] < 0.01 * extent
    mesh.translate((0.0, 0.0, 0.05 * extent))  # off the ground plane
    assert surface_chamfer(mesh, truth, static_surface_distance, samples=50_000)["chamfer"] > 0.02 * extent


def test_surface_depth_takes_the_median_where_the_renderer_gives_one_and_leaves_out_pixels_without():
    opacity = torch.tensor([[[0.9], [0.9], [0.3]]])  # [1, 3, 1]
    rendered = RenderOutput(torch.zeros(1, 3, 3), opacity * 2.0, opacity, median_depth=torch.tensor([[[2.5], [0.0],
                                                                                                      [4.0]]]))
    z, keep = surface_depth(rendered, 0.5, "median")
    assert keep.tolist() == [[True, False, False]] and z.tolist() == [[2.5, 0.0, 0.0]]
    z, keep = surface_depth(rendered, 0.5, "expected")
    assert keep.tolist() == [[True, True, False]] and torch.allclose(z, torch.tensor([[2.0, 2.0, 0.0]]))
