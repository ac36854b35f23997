"""Benchmark: static NeRF on the shared lego (400x400) on this machine -> bench/results/static_<model>.json.

Trains ``--model`` for ``--minutes`` of training time, evaluates the test split (every ``--every``-th view;
1 = all 200), and records training rays/s, peak resident memory and rendering seconds per image.

    .venv/bin/python bench/static_nerf.py --model fast --minutes 10
    .venv/bin/python bench/static_nerf.py --model nerf --preset small --minutes 60 --every 8
    .venv/bin/python bench/static_nerf.py --split val --every 2 --tag val-min-weight-1e-4 \
        --overrides '{"train_min_weight": 1e-4}'

A preset decision is screened on ``--split val`` with a ``--tag`` (docs/TUNING.md); the untagged record on
``test`` is the headline.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models import fused  # noqa: E402
from pipeline.evaluate import evaluate  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.render import OrbitConfig, render_orbit  # noqa: E402
from pipeline.train import TrainConfig, train  # noqa: E402

LEGO = ROOT / ".." / "shared" / "data" / "nerf_synthetic" / "lego"


def _relative(path: Path) -> str:
    """``path`` relative to the repository root (the report finds runs and data from there)."""
    import os

    return os.path.relpath(Path(path).resolve(), ROOT)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", default="fast")
    parser.add_argument("--preset", default=None)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--snapshot-minutes", type=float, default=None,
                        help="also evaluate the same run after this many minutes (the lr schedule spans --minutes)")
    parser.add_argument("--data", type=Path, default=LEGO)
    parser.add_argument("--downscale", type=int, default=1, help="1 = 400x400 lego")
    parser.add_argument("--orbit-frames", type=int, default=0, help="also render an orbit video of this many frames")
    parser.add_argument("--run", type=Path, default=None)
    parser.add_argument("--split", choices=("test", "val"), default="test",
                        help="the split scored: val for a screen, test only for the headline")
    parser.add_argument("--overrides", default="", help='JSON model overrides, e.g. \'{"train_min_weight": 1e-4}\'')
    parser.add_argument("--tag", default="", help="suffix of the run folder and the result file (a screen's name)")
    args = parser.parse_args()
    suffix = f"_{args.tag}" if args.tag else ""
    run = args.run or ROOT / "runs" / f"bench_lego_{args.model}_{args.minutes:g}min{suffix}"
    overrides = json.loads(args.overrides) if args.overrides else {}
    config = TrainConfig(data=str(args.data), model=args.model, preset=args.preset, steps=10**7,
                         max_minutes=args.snapshot_minutes or args.minutes, schedule_minutes=args.minutes,
                         downscale=args.downscale, model_overrides=overrides)
    start = time.perf_counter()
    summary = train(config, run, overwrite=True)
    snapshots = []
    if args.snapshot_minutes:  # evaluate, then resume exactly where it stopped, on the same lr schedule
        early = evaluate(run, args.split, every=args.every)
        snapshots.append({"train_minutes": args.snapshot_minutes, "steps": summary["step"],
                          f"{args.split}_psnr": early["psnr"], f"{args.split}_ssim": early["ssim"]})
        resumed = train(TrainConfig(data=str(args.data), model=args.model, steps=10**7, max_minutes=args.minutes),
                        run, resume=True)
        rays = summary["rays_per_second"] * summary["seconds"] + resumed["rays_per_second"] * (
            resumed["seconds"] - summary["seconds"])
        summary = {**resumed, "rays_per_second": round(rays / resumed["seconds"], 1)}
    metrics = evaluate(run, args.split, every=args.every)
    if args.orbit_frames:
        render_orbit(run, OrbitConfig(frames=args.orbit_frames))
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    result = {
        "cpu": cpu_record(), "model": args.model, "preset": json.loads((run / "config.json").read_text())["train"]["preset"],
        "data": _relative(args.data), "run": _relative(run), "resolution": metrics["resolution"],
        "tag": args.tag, "overrides": overrides, "split": args.split,
        "train_minutes": args.minutes, "steps": summary["step"], "train_seconds": summary["seconds"],
        "train_rays_per_second": summary["rays_per_second"],
        **{f"{args.split}_{key}": metrics[key] for key in ("psnr", "psnr_pooled", "ssim", "ssim_valid")},
        f"{args.split}_images": metrics["num_images"],
        f"{args.split}_every": args.every, "render_seconds_per_image": metrics["seconds_per_image"],
        "peak_memory_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2),
        "wall_seconds": round(time.perf_counter() - start, 1), "snapshots": snapshots,
        "psnr_curve": [{"seconds": r["seconds"], "psnr": r["psnr"]} for r in log[:: max(1, len(log) // 50)]],
        "torch": torch.__version__, "threads": torch.get_num_threads(),
        "plane_kernel": fused.kernel_name(),
    }
    out = ROOT / "bench" / "results" / f"static_{args.model}_{args.minutes:g}min{suffix}.json"
    atomic_write_json(out, result)
    print(json.dumps({k: v for k, v in result.items() if k != "psnr_curve"}, indent=2))


if __name__ == "__main__":
    main()
