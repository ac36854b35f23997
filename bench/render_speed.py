"""Benchmark: seconds to render a test view of a run, with the colour shaded from the density pass's features
(``FastField.from_geometry``, the default) against a second full field query (the previous path,
``shade_from_density_pass = False``), the same views alternately -> bench/results/render_speed.json.

    .venv/bin/python bench/render_speed.py --run runs/bench_lego_fast_10min --views 6
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from pipeline.evaluate import load_run, render_view  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "bench_lego_fast_10min")
    parser.add_argument("--views", type=int, default=6)
    args = parser.parse_args()
    loaded = load_run(args.run)
    renderer = loaded.model
    if not hasattr(renderer, "field") or not hasattr(renderer.field, "from_geometry"):
        raise SystemExit(f"{args.run}: its renderer's field has no from_geometry shortcut to compare")
    test = loaded.dataset.split("test")
    indices = list(range(0, len(test), max(1, len(test) // args.views)))[:args.views]
    seconds = {"shortcut": [], "second_lookup": []}
    largest = 0.0
    render_view(loaded, test.cameras, indices[0], None)  # warm up
    for i in indices:
        outs = {}
        for name, shortcut in (("shortcut", True), ("second_lookup", False)):
            renderer.shade_from_density_pass = shortcut
            start = time.perf_counter()
            outs[name] = render_view(loaded, test.cameras, i, None)
            seconds[name].append(time.perf_counter() - start)
        largest = max(largest, float((outs["shortcut"].rgb - outs["second_lookup"].rgb).abs().max()))
    median = {k: round(statistics.median(v), 3) for k, v in seconds.items()}
    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "views": len(indices), "resolution": [int(test.cameras.height[0]),
                                                                          int(test.cameras.width[0])],
              "seconds_per_view_median": median, "speedup": round(median["second_lookup"] / median["shortcut"], 3),
              "max_abs_rgb_difference": largest}
    atomic_write_json(ROOT / "bench" / "results" / "render_speed.json", record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
