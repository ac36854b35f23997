"""A tiny synthetic moving scene for the dynamic models' tests: a ball that slides along x while one camera
circles it (monocular: every frame is a new view at a new time), written as a tiny-D-NeRF-style ``.npz``, and a
short training run scored on its held-out frames (novel views at novel times)."""

from __future__ import annotations

import math

import numpy as np
import torch

from geometry import Cameras, RayBundle, image_rays, look_at, opencv_to_opengl_c2w
from pipeline.evaluate import evaluate
from pipeline.train import TrainConfig, train

SIZE, FRAMES, FOCAL = 24, 48, 30.0
RADIUS, TRAVEL = 0.4, 1.2  # the ball slides from x = -TRAVEL / 2 at t = 0 to +TRAVEL / 2 at t = 1


def ball_center(t: float, travel: float = TRAVEL) -> torch.Tensor:
    return torch.tensor([travel * (t - 0.5), 0.0, 0.0], dtype=torch.float64)


def render_ball(rays: RayBundle, t: float, radius: float = RADIUS, travel: float = TRAVEL) -> torch.Tensor:
    """Exact colour ``[..., 3]``: the ball's normal as colour where a ray hits it, black elsewhere."""
    d = torch.nn.functional.normalize(rays.directions.double(), dim=-1)
    oc = rays.origins.double() - ball_center(t, travel)
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - radius**2)
    hit = disc > 0
    s = -b - disc.clamp(min=0).sqrt()
    normal = (oc + s[..., None] * d) / radius
    return torch.where(hit[..., None], 0.5 + 0.45 * normal, torch.zeros_like(normal)).float()


def cameras() -> Cameras:
    angles = torch.linspace(0, 2 * math.pi, FRAMES + 1, dtype=torch.float64)[:-1]
    eyes = torch.stack([2.5 * angles.cos(), 2.5 * angles.sin(), 0.8 + 0.3 * torch.sin(3 * angles)], dim=-1)
    c2w = look_at(eyes, torch.zeros_like(eyes), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(eyes))
    return Cameras.from_params(FOCAL, FOCAL, SIZE / 2, SIZE / 2, SIZE, SIZE, c2w)


def write_scene(folder, radius: float = RADIUS, travel: float = TRAVEL, **extra) -> str:
    """The scene as a tiny-D-NeRF-style ``.npz`` (images, OpenGL poses, times, focal, any ``extra`` arrays such as
    near and far): every 8th frame held out."""
    views = cameras()
    times = np.linspace(0, 1, FRAMES)
    images = np.stack([render_ball(image_rays(views, i, 0.1, 10.0), float(times[i]), radius, travel).numpy()
                       for i in range(FRAMES)])
    path = folder / f"ball_{radius:g}_{travel:g}.npz"
    np.savez(path, images=images.astype(np.float32), poses=opencv_to_opengl_c2w(views.c2w.double()).numpy(),
             times=times.astype(np.float32), focal=FOCAL, **extra)
    return str(path)


def train_and_score(data: str, tmp_path, model: str, preset: str, steps: int, **overrides) -> tuple[float, float]:
    """Held-out PSNR before training (step 0) and after ``steps``."""
    run = tmp_path / model
    config = TrainConfig(data=data, model=model, preset=preset, steps=steps, seed=0, log_every=50,
                         checkpoint_every=10**6, **overrides)
    train(TrainConfig(**{**config.__dict__, "steps": 1}), run, overwrite=True, show_progress=False)
    before = evaluate(run, "test", show_progress=False)["psnr"]
    train(config, run, overwrite=True, show_progress=False)
    return before, evaluate(run, "test", show_progress=False)["psnr"]
