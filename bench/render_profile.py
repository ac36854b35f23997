"""Benchmark: where rendering a test view of a run spends its time -> bench/results/render_profile_<name>.json.

Renders ``--views`` test views as ``vidnerf eval`` does (:func:`pipeline.loaded_run.render_view`), timed, and
counts per view the samples marched (the density pass sees them) and shaded (the colour MLP sees them); then
renders the same views again under ``torch.profiler`` and records the ``--ops`` operators with the most self
time per view (the profiler's own overhead is in these, not in the timed renders). Nothing else should run
meanwhile.

    .venv/bin/python bench/render_profile.py --run runs/bench_dynamic/fastdyn_lego --views 4 --ops 20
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
from models import fused  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.loaded_run import load_run, render_view, time_of  # noqa: E402


def top_operators(profile, views: int, count: int) -> list[dict]:
    """The ``count`` operators with the most self CPU time, in milliseconds per view."""
    rows = sorted(profile.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:count]
    return [{"op": e.key, "self_ms_per_view": round(e.self_cpu_time_total / 1e3 / views, 2),
             "calls_per_view": round(e.count / views, 1)} for e in rows]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--ops", type=int, default=20, metavar="N")
    parser.add_argument("--tag", default="", help="suffix of the result file (default: the run folder's name)")
    args = parser.parse_args()
    fused.flush_denormals()  # as eval does
    loaded = load_run(args.run)
    test = loaded.dataset.split("test")
    indices = list(range(0, len(test), max(1, len(test) // args.views)))[:args.views]
    render_view(loaded, test.cameras, indices[0], time_of(test, indices[0]))  # warm up
    seconds, marched, shaded = [], [], []
    for i in indices:
        start = time.perf_counter()
        out = render_view(loaded, test.cameras, i, time_of(test, i))
        seconds.append(time.perf_counter() - start)
        per_ray = out.per_ray()
        if "marched_per_ray" in per_ray:  # a chunk's average, the same for each of its rays: sum = the chunk's
            marched.append(float(per_ray["marched_per_ray"].sum()))
        if "samples_per_ray" in per_ray:
            shaded.append(float(per_ray["samples_per_ray"].sum()))
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as profile:
        for i in indices:
            render_view(loaded, test.cameras, i, time_of(test, i))
    name = args.tag or Path(args.run).name
    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "step": loaded.step, "views": indices,
              "resolution": [int(test.cameras.height[0]), int(test.cameras.width[0])],
              "seconds_per_view": [round(s, 3) for s in seconds],
              "seconds_per_view_median": round(statistics.median(seconds), 3),
              "samples_marched_per_view": round(statistics.mean(marched)) if marched else None,
              "samples_shaded_per_view": round(statistics.mean(shaded)) if shaded else None,
              "top_operators": top_operators(profile, len(indices), args.ops)}
    atomic_write_json(ROOT / "bench" / "results" / f"render_profile_{name}.json", record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
