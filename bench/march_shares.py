"""Benchmark (a count): where one rendered view's marched samples go -> bench/results/march_shares_<tag>.json.

Marches the view's rays as a render does (``OccupancyRenderer.march`` through its ``image_grid``, in chunks of
8,192 rays) and counts the samples by kind: behind an opaque surface (transmittance already at or below
``early_stop``: marched only because a kernel round goes on past the surface), in front without weight (weight
at or below ``early_stop``) and shaded (the rest, what the colour MLP sees). ``--slack``: the kernel rounds'
``predict_slack`` (default the renderer's; -1: no predicted stops).

    .venv/bin/python bench/march_shares.py --run runs/bench_lego_fast_10min_val-s26 --split val --view 0
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from geometry import image_rays, packed_weights  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.loaded_run import load_run, time_of  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--view", type=int, default=0)
    parser.add_argument("--slack", type=int, default=None, help="the renderer's predict_slack (-1: none)")
    parser.add_argument("--tag", default="", help="suffix of the result file (default: the run folder's name)")
    args = parser.parse_args()
    loaded = load_run(args.run)
    renderer, views = loaded.model, loaded.dataset.split(args.split)
    if not hasattr(renderer, "march"):
        raise SystemExit("the run's renderer does not march an occupancy grid")
    if args.slack is not None:
        renderer.predict_slack = None if args.slack < 0 else args.slack
    time_value = time_of(views, args.view)
    rays = image_rays(views.cameras, args.view, loaded.dataset.near, loaded.dataset.far, time_value).reshape(-1)
    grid = renderer.image_grid(time_value)  # refined for a dynamic render's time, else the trained grid
    counts = dict(marched=0, behind=0, front_without_weight=0, shaded=0, rays_with_samples_behind=0)
    with torch.no_grad():
        for start in range(0, rays.shape[0], 8192):
            ids, t, sigma, _ = renderer.march(rays[start:start + 8192], False, grid=grid)
            weights, transmittance, _ = packed_weights(sigma, torch.full_like(t, renderer.render_step_size), ids)
            behind = transmittance <= renderer.early_stop
            counts["marched"] += ids.numel()
            counts["behind"] += int(behind.sum())
            counts["rays_with_samples_behind"] += int(torch.unique(ids[behind]).numel())
            counts["front_without_weight"] += int((~behind & (weights <= renderer.early_stop)).sum())
            counts["shaded"] += int((weights > renderer.early_stop).sum())
    shares = {k: round(counts[k] / max(counts["marched"], 1), 3) for k in ("behind", "front_without_weight", "shaded")}
    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "split": args.split, "view": args.view, "step": loaded.step,
              "predict_slack": renderer.predict_slack, **counts,
              "shares": shares}
    name = args.tag or Path(args.run).name
    atomic_write_json(ROOT / "bench" / "results" / f"march_shares_{name}.json", record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
