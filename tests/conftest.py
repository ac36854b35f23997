"""Shared fixtures: CPU first, the device as a fixture, and random synthetic cameras."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from geometry import Cameras, look_at
from pipeline.data.synthetic import SyntheticConfig, render_synthetic_video, write_synthetic_video

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _xdist_workers() -> int:
    return int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))


def pytest_configure(config) -> None:
    """Under pytest-xdist (``make test`` runs one worker a core) each worker gets its share of the cores, and so do
    the processes it starts (CLI subprocesses, ranks): workers of all the cores' threads each would fight over
    them."""
    workers = _xdist_workers()
    if workers > 1:
        threads = max(1, (os.cpu_count() or 1) // workers)
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)


def pytest_collection_modifyitems(config, items) -> None:
    """Under pytest-xdist, the files with slow tests first (in their order): the workers take files in this order
    (``--no-loadscope-reorder``), so the long ones start together and the many short files fill in after them."""
    if _xdist_workers() > 1:
        slow = {item.path for item in items if item.get_closest_marker("slow")}
        items.sort(key=lambda item: item.path not in slow)


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory) -> Path:
    """A tiny static synthetic dataset (8 frames, 32x24, exact cameras), written once per test module."""
    out = tmp_path_factory.mktemp("scene") / "scene"
    video = render_synthetic_video(SyntheticConfig(num_frames=8, width=32, height=24, dynamic=False), False)
    write_synthetic_video(video, out)
    return out


@pytest.fixture(scope="module")
def synthetic_video(tmp_path_factory) -> Path:
    """A tiny dynamic synthetic video (8 frames, 32x24, the moving sphere), written once per test module."""
    out = tmp_path_factory.mktemp("video") / "video"
    write_synthetic_video(render_synthetic_video(SyntheticConfig(num_frames=8, width=32, height=24), False), out)
    return out


def train_interrupted_at(config, run: Path, step: int, monkeypatch) -> None:
    """Train ``config`` into ``run`` as if Ctrl-C came while step ``step``'s batch was drawn (the checkpoint
    then holds what ``train`` saves on an interrupt)."""
    import pipeline.train_loop as trainer
    from pipeline.train import train

    original, calls = trainer.sample_batch, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == step:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(trainer, "sample_batch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(config, run, show_progress=False)
    monkeypatch.setattr(trainer, "sample_batch", original)


def random_c2w(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """``n`` random rigid OpenCV c2w [n, 4, 4]: cameras at random points looking at random targets."""
    eyes = torch.randn(n, 3, generator=generator, dtype=dtype) * 3
    targets = torch.randn(n, 3, generator=generator, dtype=dtype) * 0.5
    ups = torch.nn.functional.normalize(torch.randn(n, 3, generator=generator, dtype=dtype), dim=-1)
    return look_at(eyes, targets, ups)


def random_cameras(n: int, seed: int = 0, distortion: bool = False, dtype=torch.float64) -> Cameras:
    g = torch.Generator().manual_seed(seed)
    width = 64 + int(torch.randint(0, 64, (1,), generator=g))
    height = 48 + int(torch.randint(0, 64, (1,), generator=g))
    fx = 40 + 80 * torch.rand(n, generator=g, dtype=dtype)
    fy = fx * (0.9 + 0.2 * torch.rand(n, generator=g, dtype=dtype))
    cx = width / 2 + 4 * (torch.rand(n, generator=g, dtype=dtype) - 0.5)
    cy = height / 2 + 4 * (torch.rand(n, generator=g, dtype=dtype) - 0.5)
    dist = None
    if distortion:
        # magnitudes like a phone camera's COLMAP OPENCV fit (fox: k1 ~ 0.04, p ~ 1e-3)
        dist = torch.stack([
            0.1 * (torch.rand(n, generator=g, dtype=dtype) - 0.5),
            0.05 * (torch.rand(n, generator=g, dtype=dtype) - 0.5),
            0.004 * (torch.rand(n, generator=g, dtype=dtype) - 0.5),
            0.004 * (torch.rand(n, generator=g, dtype=dtype) - 0.5),
        ], dim=-1)
    return Cameras.from_params(fx, fy, cx, cy, width, height, random_c2w(n, g, dtype), dist)
