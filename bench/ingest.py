"""Benchmark: ``vidnerf ingest`` on the shared real captures -> bench/results/ingest.json.

- ``apple``: ``../shared/data/videos/apple.mp4`` (50 frames, 1296x720): frames registered and wall time per stage.
- ``fox``: ``../shared/data/fox/images`` (67 photos, 1080x1920): frames registered, and the recovered cameras
  against ``fox/transforms.json`` (instant-ngp's COLMAP poses) after a Sim(3) alignment: rotation error,
  position error as a fraction of the trajectory's extent, focal length relative to theirs.

    .venv/bin/python bench/ingest.py            # both
    .venv/bin/python bench/ingest.py --only fox
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # bench/ is run as a script, not installed

from bench.cpu import cpu_record  # noqa: E402
from pipeline.ingest.ingest import IngestConfig, ingest, pose_accuracy  # noqa: E402
from pipeline.ingest.sfm import SfmConfig  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402

DATA = ROOT / ".." / "shared" / "data"
CAPTURES = {"apple": DATA / "videos" / "apple.mp4", "fox": DATA / "fox" / "images"}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", choices=sorted(CAPTURES), default=None)
    parser.add_argument("--mapper", default="incremental")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "ingest.json")
    parser.add_argument("--train-minutes", type=float, default=0.0,
                        help="then train fast on the apple dataset this long and render an orbit (frames saved "
                             "to bench/results/apple_orbit.jpg)")
    args = parser.parse_args()
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name, source in CAPTURES.items():
        if args.only and name != args.only:
            continue
        dataset = ROOT / "data" / f"bench_{name}"
        config = IngestConfig(sfm=SfmConfig(mapper=args.mapper))
        start = time.perf_counter()
        report = ingest(source, dataset, config, overwrite=True)
        entry = {"source": os.path.relpath(source.resolve(), ROOT), "dataset": os.path.relpath(dataset, ROOT),
                 "wall_seconds": time.perf_counter() - start, "threads": os.cpu_count(), "cpu": cpu_record(),
                 **{k: report[k] for k in ("frames_extracted", "frames_registered", "registered_fraction",
                                           "mean_reprojection_error", "mean_track_length", "num_points3D",
                                           "num_models", "matcher", "mapper", "camera", "image_size", "seconds",
                                           "warnings")}}
        if name == "fox":
            entry["against_reference"] = pose_accuracy(dataset, source.parent / "transforms.json", by_name=True)
        if name == "apple" and args.train_minutes > 0:
            entry["train"] = train_and_orbit(dataset, args.train_minutes, args.out.parent / "apple_orbit.jpg")
        results[f"{name}_{args.mapper}"] = entry
        print(json.dumps({name: entry}, indent=1))
    atomic_write_json(args.out, results)


def train_and_orbit(dataset: Path, minutes: float, strip_path: Path) -> dict:
    """``vidnerf train --data DATASET --downscale 2 --max-minutes M`` -> held-out PSNR -> an 8-frame orbit at
    half size -> a strip of four of its frames."""
    import imageio.v3 as iio
    import numpy as np

    from pipeline.evaluate import evaluate
    from pipeline.render import OrbitConfig, render_orbit
    from pipeline.train import TrainConfig, train

    run = ROOT / "runs" / dataset.name
    summary = train(TrainConfig(data=str(dataset), model="fast", steps=10**7, max_minutes=minutes, downscale=2),
                    run, overwrite=True)
    metrics = evaluate(run, "test")
    orbit = render_orbit(run, OrbitConfig(frames=8, fps=8, scale=0.5))  # ~7 s a half-size frame on 2 cores
    frames = iio.imread(orbit["orbit"])
    picks = [frames[i] for i in (0, 2, 4, 6)]
    height = picks[0].shape[0]
    scale = 160 / height
    import cv2

    strip = np.concatenate([cv2.resize(f, (round(f.shape[1] * scale), 160), interpolation=cv2.INTER_AREA)
                            for f in picks], axis=1)
    iio.imwrite(strip_path, strip, quality=85)
    return {"run": os.path.relpath(run, ROOT), "minutes": minutes, "steps": summary["step"],
            "rays_per_second": summary["rays_per_second"], "test_psnr": metrics["psnr"], "test_ssim": metrics["ssim"],
            "test_images": metrics["num_images"], "resolution": metrics["resolution"],
            "orbit": os.path.relpath(orbit["orbit"], ROOT), "orbit_strip": os.path.relpath(strip_path, ROOT)}


if __name__ == "__main__":
    main()
