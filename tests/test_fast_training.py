"""``fast`` on a scene with known geometry: a smooth-coloured ball seen from an orbit of cameras, rendered
analytically. Training for a few seconds must reach a high held-out PSNR, and the rendered depth must match
the ball's true depth."""

from __future__ import annotations

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from geometry import Cameras, OrbitSpec, RayBundle, image_rays, orbit
from pipeline.data.synthetic import transforms_payload
from pipeline.io import atomic_write_json
from pipeline.loaded_run import load_run, render_view
from pipeline.metrics import psnr
from pipeline.train import TrainConfig, train

RADIUS = 0.8
SIZE = 40
VIEWS = 48


def trace_ball(rays: RayBundle) -> tuple[torch.Tensor, torch.Tensor]:
    """Colour ``[..., 3]`` (0.5 + 0.45 * normal, over white) and z-depth ``[...]`` (inf on a miss) of a ball of
    ``RADIUS`` at the origin."""
    o, d = rays.origins.double(), rays.directions.double()
    a, b, c = (d * d).sum(-1), 2 * (o * d).sum(-1), (o * o).sum(-1) - RADIUS**2
    disc = b * b - 4 * a * c
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
    hit = disc > 0
    normal = (o + t[..., None] * d) / RADIUS
    color = torch.where(hit[..., None], 0.5 + 0.45 * normal, torch.ones_like(normal))
    return color.float(), torch.where(hit, t, torch.full_like(t, math.inf)).float()


@pytest.fixture(scope="module")
def ball_scene(tmp_path_factory) -> tuple[Path, Cameras]:
    root = tmp_path_factory.mktemp("ball")
    spec = OrbitSpec(center=torch.zeros(3, dtype=torch.float64), radius=3.0,
                     up=torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), elevation_deg=25.0)
    c2w = orbit(spec, VIEWS)
    c2w[1::2] = orbit(OrbitSpec(spec.center, spec.radius, spec.up, -15.0), VIEWS)[1::2]  # two rings of views
    focal = 0.5 * SIZE / math.tan(math.radians(25))
    cameras = Cameras.from_params(focal, focal, SIZE / 2, SIZE / 2, SIZE, SIZE, c2w)
    (root / "images").mkdir()
    paths = []
    for i in range(VIEWS):
        color, _ = trace_ball(image_rays(cameras, i, 0.1, 10.0))
        paths.append(f"images/{i:03d}.png")
        iio.imwrite(root / paths[-1], (color.numpy() * 255 + 0.5).astype(np.uint8))
    payload = transforms_payload(cameras, paths, np.zeros(VIEWS))
    for frame in payload["frames"]:
        del frame["time"]
    atomic_write_json(root / "transforms.json", {**payload, "aabb": [[-1.0] * 3, [1.0] * 3], "near": 1.0,
                                                 "far": 5.0})
    return root, cameras


@pytest.mark.slow
def test_fast_learns_a_ball_to_high_psnr_in_seconds_with_the_true_depth(ball_scene, tmp_path):
    root, cameras = ball_scene
    # the finest planes about as fine as the pixels' footprint on the ball (40 px images); coarse levels first
    config = TrainConfig(data=str(root), model="fast", preset="small", steps=300, seed=0, log_every=50, lr=2e-2,
                         lr_final=2e-3, model_overrides={"resolutions": (16, 32, 64), "hidden": 64, "tv_weight": 1e-3})
    train(config, tmp_path / "run", show_progress=False)
    loaded = load_run(tmp_path / "run")
    test = loaded.dataset.split("test")
    scores, depth_errors = [], []
    for i in range(len(test)):
        out = render_view(loaded, test.cameras, i)
        target = test.images[i].float() / 255.0
        scores.append(psnr(out.rgb, target))
        _, true_depth = trace_ball(image_rays(test.cameras, i, 0.1, 10.0))
        # depth where the ray surely ends: D / opacity is the expected depth given that it ends
        inside = torch.isfinite(true_depth) & (out.opacity[..., 0] > 0.9)
        depth = out.depth[..., 0] / out.opacity[..., 0].clamp(min=1e-6)
        depth_errors.append((depth[inside] - true_depth[inside]).abs() / true_depth[inside])
    errors = torch.cat(depth_errors)
    assert min(scores) > 30.0, scores
    # within a few marching steps of the surface (a step is 1/64 of the box, 0.7 % of the depth); measured over
    # seeds 0-2 and two random streams: median 1.9-2.8 %, 90th percentile 5.1-7.3 % (the rims)
    assert float(errors.median()) < 0.035 and float(errors.quantile(0.9)) < 0.09, errors.quantile(torch.tensor([0.5, 0.9]))
