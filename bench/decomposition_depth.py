"""Diagnostic: where a decomposition puts the moving sphere along the rays that see it -> bench/results/
decomposition/depth_<run name>.json.

For each frame of a split of a ``decomp`` run on the synthetic video (``bench/decomposition.py``'s, which has
the exact depth of every frame), the pixels of the sphere's true mask are marched densely from the near plane
to just before the true surface, through the run's occupancy grid, and per frame it records (10/50/90 %
quantiles over those pixels):
- ``dynamic_ahead``: the dynamic field's opacity before the true surface (1: it holds the sphere, or something
  in front of it);
- ``dynamic_surface_offset``: where the dynamic opacity crosses 1/2, minus the true depth (negative: nearer the
  camera than the sphere is);
- ``static_ahead``: the static field's opacity before the true surface, and ``static_before_dynamic``, the part
  of it in front of the dynamic field's surface (what dims the mask);
- ``static_ahead_seen_by``: how many training frames see the places where the static field holds that opacity
  (each weighted by its share of it): frames into whose image a place projects no deeper than the frame's
  exact depth there (plus a cell of the grid). Few would mean a static ghost only the sphere's own frames see.

    .venv/bin/python bench/decomposition_depth.py --run runs/bench_decomposition/synthetic_decomp --split test
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from bench.decomposition import RESULTS  # noqa: E402
from geometry.compositing import weights_from_density  # noqa: E402
from geometry.rays import image_rays  # noqa: E402
from pipeline.data.references import LayerReferences  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.loaded_run import load_run  # noqa: E402

SAMPLES = 128  # along each ray, from the near plane to just before the true surface
GAP = 0.03  # world units before the true surface where the march stops


def seen_by(points: torch.Tensor, cameras, depths: torch.Tensor, tolerance: float) -> torch.Tensor:
    """``[P]`` the number of the cameras (``depths [N, H, W]``, their exact z-depth, inf for the sky) whose
    image a world point of ``points [P, 3]`` falls in, no deeper than the depth of the pixel it falls in plus
    ``tolerance``."""
    world = points.to(cameras.c2w.dtype).expand(len(cameras), -1, -1)  # [N, P, 3], one copy per camera
    w2c = cameras.w2c
    z = (torch.einsum("nij,npj->npi", w2c[:, :3, :3], world) + w2c[:, None, :3, 3])[..., 2]
    pixels = cameras.project(world)
    h, w = depths.shape[1:]
    u, v = pixels[..., 0].floor().long(), pixels[..., 1].floor().long()
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    frame = torch.arange(len(cameras))[:, None]
    surface = depths[frame, v.clamp(0, h - 1), u.clamp(0, w - 1)].to(z)
    return (inside & (z <= surface + tolerance)).sum(0)


def quantiles(values: torch.Tensor) -> list[float] | None:
    return [round(float(q), 3) for q in np.quantile(values.numpy(), [0.1, 0.5, 0.9])] if values.numel() else None


def true_depth(data: Path, name: str, size: tuple[int, int]) -> torch.Tensor:
    """The frame's exact z-depth at ``size`` (H, W): the nearest depth of each block of full-resolution pixels."""
    depth = torch.from_numpy(np.load(data / "depth.npy")[int(name.split("_")[-1])])[None, None]
    factor = depth.shape[-1] // size[1]
    return -torch.nn.functional.max_pool2d(-depth, factor)[0, 0] if factor > 1 else depth[0, 0]


def weighted_quantiles(values: torch.Tensor, weights: torch.Tensor) -> list[float] | None:
    """The 10/50/90 % quantiles of ``values [P]`` with each counted by its ``weights [P]``."""
    if float(weights.sum()) <= 0:
        return None
    ordered, order = values.sort()
    cumulative = weights[order].cumsum(0) / weights.sum()
    return [round(float(ordered[torch.searchsorted(cumulative, q).clamp(max=len(values) - 1)]), 1)
            for q in (0.1, 0.5, 0.9)]


@torch.no_grad()
def frame_record(loaded, split, index: int, data: Path, references: LayerReferences,
                 count_seen: Callable[[torch.Tensor], torch.Tensor]) -> dict:
    """``count_seen``: for world points ``[P, 3]``, how many training frames see each (:func:`seen_by`)."""
    dataset, field, grid = loaded.dataset, loaded.model.field, loaded.model.grid
    time = float(split.times[index])
    rays = image_rays(split.cameras, index, dataset.near, dataset.far, time)
    size = tuple(rays.shape[:2])
    mask = references.load("mask", split.names[index], size[1], size[0])
    rays, depth = rays[mask], true_depth(data, split.names[index], size)[mask]
    t = dataset.near + (depth[:, None] - GAP - dataset.near) * torch.linspace(0, 1, SAMPLES)[None]
    points = rays.origins[:, None] + t[..., None] * rays.directions[:, None]
    times = torch.full((points.numel() // 3, 1), time)
    occupied = grid.query(points.reshape(-1, 3), times).reshape(t.shape).float()
    step = (t[:, 1:2] - t[:, :1]) * rays.directions.norm(dim=-1, keepdim=True)
    static = field.static.density(points.reshape(-1, 3)).reshape(t.shape) * occupied * step
    dynamic = field.dynamic.density(points.reshape(-1, 3), times).reshape(t.shape) * occupied * step
    dynamic_cum, static_cum = 1 - torch.exp(-dynamic.cumsum(1)), 1 - torch.exp(-static.cumsum(1))
    crossing = (dynamic_cum > 0.5).float().argmax(1, keepdim=True)
    held = dynamic_cum[:, -1] > 0.5
    static_weights = weights_from_density(static, torch.ones_like(static))[0]  # `static` is already sigma * step
    counts = count_seen(points.reshape(-1, 3)).float()
    return {"name": split.names[index], "time": round(time, 4), "true_pixels": int(mask.sum()),
            "dynamic_ahead": quantiles(dynamic_cum[:, -1]), "static_ahead": quantiles(static_cum[:, -1]),
            "dynamic_surface_offset": quantiles((t.gather(1, crossing)[:, 0] - depth)[held]),
            "static_before_dynamic": quantiles(static_cum.gather(1, crossing)[:, 0][held]),
            "pixels_held": int(held.sum()),
            "static_ahead_seen_by": weighted_quantiles(counts, static_weights.reshape(-1))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--split", default="heldout_times")
    args = parser.parse_args()
    loaded = load_run(args.run, "cpu")
    split = loaded.dataset.split(args.split)
    data = Path(loaded.config.data)
    references = LayerReferences.find(data)
    if "mask" not in references.files:
        raise SystemExit(f"{data}: {references.missing['mask']}; this diagnostic needs the synthetic video's masks")
    train = loaded.dataset.split("train")
    size = (int(train.cameras.height[0]), int(train.cameras.width[0]))
    train_depths = torch.stack([true_depth(data, name, size) for name in train.names])
    tolerance = float(loaded.model.grid.cell_size.max())

    def count_seen(points: torch.Tensor) -> torch.Tensor:
        return seen_by(points, train.cameras, train_depths, tolerance)

    frames = [frame_record(loaded, split, i, data, references, count_seen) for i in range(len(split))]
    record = {"cpu": cpu_record(), "run": str(args.run), "split": args.split, "step": loaded.step,
              "training_frames": len(train), "frames": frames}
    atomic_write_json(RESULTS / f"depth_{args.run.name}.json", record)
    for frame in frames:
        print(json.dumps(frame))


if __name__ == "__main__":
    main()
