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
import time
from pathlib import Path

from pipeline.ingest import IngestConfig, ingest, pose_accuracy
from pipeline.io import atomic_write_json
from pipeline.sfm import SfmConfig

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
CAPTURES = {"apple": DATA / "videos" / "apple.mp4", "fox": DATA / "fox" / "images"}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", choices=sorted(CAPTURES), default=None)
    parser.add_argument("--mapper", default="incremental")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "ingest.json")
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
                 "wall_seconds": time.perf_counter() - start, "threads": os.cpu_count(),
                 **{k: report[k] for k in ("frames_extracted", "frames_registered", "registered_fraction",
                                           "mean_reprojection_error", "mean_track_length", "num_points3D",
                                           "num_models", "matcher", "mapper", "camera", "image_size", "seconds",
                                           "warnings")}}
        if name == "fox":
            entry["against_reference"] = pose_accuracy(dataset, source.parent / "transforms.json", by_name=True)
        results[f"{name}_{args.mapper}"] = entry
        print(json.dumps({name: entry}, indent=1))
    atomic_write_json(args.out, results)


if __name__ == "__main__":
    main()
