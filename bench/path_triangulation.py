"""Can the synthetic video's cameras triangulate the moving sphere from one ray a frame and a smooth path?
-> bench/results/decomposition/path_triangulation.json.

The decomposition puts the moving sphere most of a unit too near the cameras (bench/decomposition_depth.py). This
asks whether the data could place it at all: one ray a training frame through the sphere's *true* centre, from
that frame's camera (optionally moved off the centre by Gaussian noise of ``sigma`` world units, a mask
centroid's error), and :func:`geometry.triangulate_path`'s least-squares path through ``knots`` knots with its
smoothness weight. The error is each frame's path point against the true centre. When even noise-free rays give
a path far from the truth, other smooth paths fit the rays as well: a prior on smoothness alone cannot fix the
depth.

    .venv/bin/python bench/path_triangulation.py
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from bench.decomposition import RESULTS, synthetic_video  # noqa: E402
from geometry import hat_weights, triangulate_path  # noqa: E402
from pipeline.data.datasets import load_dataset  # noqa: E402
from pipeline.data.synthetic import moving_sphere  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402


def path_errors(origins: torch.Tensor, centres: torch.Tensor, times: torch.Tensor, knots: int, smoothness: float,
                sigma: float, seed: int = 0) -> dict:
    """Median and largest distance of the triangulated path to the true centres ``[N, 3]`` (world units)."""
    noise = torch.randn(centres.shape, generator=torch.Generator().manual_seed(seed), dtype=centres.dtype)
    path = triangulate_path(origins, centres + sigma * noise - origins, times, knots, smoothness)
    errors = (hat_weights(times, knots) @ path - centres).norm(dim=-1)
    return {"sigma": sigma, "knots": knots, "smoothness": smoothness, "median": round(float(errors.median()), 3),
            "max": round(float(errors.max()), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--knots", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--smoothness", type=float, nargs="+", default=[0.0, 1e-3, 1e-2])
    parser.add_argument("--sigma", type=float, nargs="+", default=[0.0, 0.05, 0.1])
    args = parser.parse_args()
    train = load_dataset(synthetic_video()).split("train")
    times = train.times.double()
    origins = train.cameras.c2w[:, :3, 3].double()
    centres = torch.tensor([moving_sphere(float(t)).center for t in times], dtype=torch.float64)
    rows = [path_errors(origins, centres, times, k, lam, sigma)
            for sigma in args.sigma for k in args.knots for lam in args.smoothness]
    for row in rows:
        print(row)
    atomic_write_json(RESULTS / "path_triangulation.json",
                      {"cpu": cpu_record(), "data": str(synthetic_video().relative_to(ROOT)), "frames": len(times),
                       "sphere_radius": moving_sphere(0.0).radius, "rows": rows})


if __name__ == "__main__":
    main()
