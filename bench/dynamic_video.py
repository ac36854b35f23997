"""Benchmark: a real monocular dynamic video end to end -> bench/results/dynamic_video.json.

``vidnerf ingest cat.mp4`` -> ``vidnerf train --model fastdyn`` -> eval on the held-out frames (every 8th, novel
views at novel times) -> a frozen-time orbit and a time sweep (circling while time runs), at ``--scale``.

    .venv/bin/python bench/dynamic_video.py --minutes 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models import fused  # noqa: E402
from pipeline.data.datasets import load_dataset  # noqa: E402
from pipeline.evaluate import camera_motion, evaluate  # noqa: E402
from pipeline.ingest.ingest import IngestConfig, ingest  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.render import OrbitConfig, render_orbit  # noqa: E402
from pipeline.train import TrainConfig, train  # noqa: E402

CAT = ROOT / ".." / "shared" / "data" / "videos" / "cat.mp4"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--video", type=Path, default=CAT)
    parser.add_argument("--model", default="fastdyn")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--frames", type=int, default=24, help="frames of each rendered video")
    parser.add_argument("--scale", type=float, default=0.5, help="rendered resolution relative to the frames")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "dynamic_video.json")
    args = parser.parse_args()
    dataset = ROOT / "data" / f"bench_{args.video.stem}"
    run = ROOT / "runs" / f"bench_{args.video.stem}_{args.model}"
    start = time.perf_counter()
    report = ingest(args.video, dataset, IngestConfig(), overwrite=True)
    ingest_seconds = time.perf_counter() - start
    summary = train(TrainConfig(data=str(dataset), model=args.model, steps=10**7, max_minutes=args.minutes),
                    run, overwrite=True)
    metrics = evaluate(run, "test")
    orbit = render_orbit(run, OrbitConfig(frames=args.frames, fps=8, scale=args.scale, time=0.0))
    sweep = render_orbit(run, OrbitConfig(frames=args.frames, fps=8, scale=args.scale, time_sweep=True))
    rel = lambda p: os.path.relpath(Path(p).resolve(), ROOT)  # noqa: E731
    result = {
        "cpu": cpu_record(), "source": rel(args.video), "dataset": rel(dataset), "run": rel(run), "model": args.model,
        "ingest": {"frames": report["frames_extracted"], "registered": report["frames_registered"],
                   "seconds": round(ingest_seconds, 1), "camera": report["camera"],
                   "mean_reprojection_error": report["mean_reprojection_error"]},
        "train_minutes": args.minutes, "steps": summary["step"], "train_rays_per_second": summary["rays_per_second"],
        "psnr": metrics["psnr"], "ssim": metrics["ssim"], "eval_images": metrics["num_images"],
        "resolution": metrics["resolution"], "render_seconds_per_image": metrics["seconds_per_image"],
        "per_image": metrics["per_image"], "orbit": rel(orbit["orbit"]), "sweep": rel(sweep["orbit"]),
        "wall_seconds": round(time.perf_counter() - start, 1), **camera_motion(load_dataset(dataset)),
        "field": json.loads((run / "config.json").read_text())["model"]["resolved"]["field"],  # every field setting
        "plane_kernel": fused.kernel_name(),
    }
    atomic_write_json(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k != "per_image"}, indent=2))


if __name__ == "__main__":
    main()
