"""Benchmark: bilinear plane lookups, forward and backward, three ways -> bench/results/plane_sampling.json.

fastdyn's late training step spends a quarter of its time in ``grid_sampler_2d_backward`` (57 of 248 ms,
bench/step_profile.py --ops). This times, at the sizes of a late fastdyn step (the levels of the default preset,
three planes each, 8 channels, ``--points`` samples), one level after another, forward then backward of a sum
of the features:

- ``grid_sample``: ``F.grid_sample`` on channel-first planes ``[P, C, H, W]`` (models/planes.py's path where its
  fused C++ kernel, models/fused.py, is not built; that kernel is timed in whole steps by bench/step_profile.py);
- ``gather``: channel-last planes ``[P*H*W, C]``, the four corners gathered by index and blended;
- ``embedding_bag``: the same corners and weights as a weighted bag sum (``F.embedding_bag``).

It checks first that the three agree (features and plane gradients, to 1e-4), then reports milliseconds per
level set (median of ``--repeats``). Nothing else should run meanwhile.

    .venv/bin/python bench/plane_sampling.py
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402


def corners(coords: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Flat cell indices ``[P, N, 4]`` (into ``[P*H*W]``) and bilinear weights ``[P, N, 4]`` of ``coords
    [P, N, 2]`` (u along W, v along H, in [-1, 1], clamped: grid_sample's align_corners=True, border)."""
    planes = coords.shape[0]
    u = (coords[..., 0].clamp(-1, 1) + 1) * 0.5 * (width - 1)
    v = (coords[..., 1].clamp(-1, 1) + 1) * 0.5 * (height - 1)
    u0 = u.floor().clamp(max=width - 2)
    v0 = v.floor().clamp(max=height - 2)
    fu, fv = u - u0, v - v0
    base = (torch.arange(planes).view(-1, 1) * height * width + v0.long() * width + u0.long())
    index = torch.stack([base, base + 1, base + width, base + width + 1], dim=-1)
    weight = torch.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], dim=-1)
    return index, weight


def by_grid_sample(planes: Tensor, coords: Tensor) -> Tensor:
    """``planes [P, C, H, W]``, ``coords [P, N, 2]`` -> ``[P, N, C]``."""
    sampled = F.grid_sample(planes, coords.unsqueeze(2), mode="bilinear", padding_mode="border", align_corners=True)
    return sampled[..., 0].transpose(1, 2)


def by_gather(planes: Tensor, coords: Tensor) -> Tensor:
    """``planes [P, H, W, C]`` (channel-last) -> ``[P, N, C]``."""
    p, h, w, c = planes.shape
    index, weight = corners(coords, h, w)
    flat = planes.reshape(p * h * w, c)
    return (flat[index] * weight.unsqueeze(-1)).sum(dim=2)


def by_embedding_bag(planes: Tensor, coords: Tensor) -> Tensor:
    """``planes [P, H, W, C]`` (channel-last) -> ``[P, N, C]``, each point a bag of its four weighted corners."""
    p, h, w, c = planes.shape
    index, weight = corners(coords, h, w)
    n = coords.shape[1]
    offsets = torch.arange(0, p * n * 4, 4)
    out = F.embedding_bag(index.reshape(-1), planes.reshape(p * h * w, c), offsets, mode="sum",
                          per_sample_weights=weight.reshape(-1))
    return out.view(p, n, c)


METHODS = {"grid_sample": by_grid_sample, "gather": by_gather, "embedding_bag": by_embedding_bag}


def level_planes(resolutions: list[int], channels: int, method: str, generator: torch.Generator) -> list[Tensor]:
    planes = []
    for r in resolutions:
        values = torch.rand(3, channels, r, r, generator=generator)
        values = values if method == "grid_sample" else values.permute(0, 2, 3, 1).contiguous()
        planes.append(values.requires_grad_())
    return planes


def step(method: str, planes: list[Tensor], coords: Tensor, probe: Tensor) -> list[Tensor]:
    loss = sum((METHODS[method](p, coords) * probe).sum() for p in planes)
    loss.backward()
    grads = [p.grad for p in planes]
    for p in planes:
        p.grad = None
    return grads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=32768)
    parser.add_argument("--resolutions", default="32,64,128,256")
    parser.add_argument("--channels", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    resolutions = [int(r) for r in args.resolutions.split(",")]
    generator = torch.Generator().manual_seed(0)
    coords = torch.rand(3, args.points, 2, generator=generator) * 2 - 1
    probe = torch.randn(3, args.points, args.channels, generator=generator)

    reference = None
    for method in METHODS:  # agreement first: same values, same gradients (channel-first for comparison)
        planes = level_planes(resolutions, args.channels, method, torch.Generator().manual_seed(1))
        features = [METHODS[method](p, coords) for p in planes]
        grads = step(method, planes, coords, probe)
        grads = grads if method == "grid_sample" else [g.permute(0, 3, 1, 2) for g in grads]
        if reference is None:
            reference = (features, grads)
            continue
        for ours, theirs in zip(features + grads, reference[0] + reference[1]):
            error = (ours - theirs).abs().max().item()
            if error > 1e-4:
                raise SystemExit(f"{method} differs from grid_sample by {error:.2e}")

    timings = {}
    for method in METHODS:
        planes = level_planes(resolutions, args.channels, method, generator)
        step(method, planes, coords, probe)  # warm up
        forward, total = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            with torch.no_grad():
                for p in planes:
                    METHODS[method](p, coords)
            forward.append(time.perf_counter() - start)
            start = time.perf_counter()
            step(method, planes, coords, probe)
            total.append(time.perf_counter() - start)
        timings[method] = {"forward_ms": round(1000 * statistics.median(forward), 2),
                           "forward_backward_ms": round(1000 * statistics.median(total), 2)}
        print(method, timings[method], flush=True)
    result = {"points": args.points, "resolutions": resolutions, "channels": args.channels, "planes_per_level": 3,
              "repeats": args.repeats, "ms_per_level_set": timings, "torch": torch.__version__,
              "threads": torch.get_num_threads(), "cpu": cpu_record()}
    out = ROOT / "bench" / "results" / f"plane_sampling{'_' + args.tag if args.tag else ''}.json"
    atomic_write_json(out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
