"""Benchmark: seconds to render a test view of a run under two settings of one speed choice, the same views
alternately -> bench/results/render_speed_<choice>.json.

- ``--choice shortcut``: the colour shaded from the density pass's features (``FastField.from_geometry``, the
  default) against a second full field query (``shade_from_density_pass = False``).
- ``--choice layout``: the plane levels stored channel-last (``models.planes.plane_parameter``, the default: the
  kernel reads them in place) against the plain layout (the kernel copies every level at every renderer forward).
- ``--choice march``: the compiled march (``models.fused.march``, the default on a CPU) against the tensor march.

Both settings must render the same image; the largest difference is recorded.

    .venv/bin/python bench/render_speed.py --run runs/bench_lego_fast_10min --views 6 --choice layout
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
from pipeline.evaluate import load_run, render_view  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402


def settings(loaded, choice: str) -> dict:
    """The two settings of ``choice`` (the default first), each a function that puts the model in it."""
    renderer = loaded.model
    if choice == "shortcut":
        if not hasattr(renderer, "field") or not hasattr(renderer.field, "from_geometry"):
            raise SystemExit("the run's renderer's field has no from_geometry shortcut to compare")
        return {"shortcut": lambda: setattr(renderer, "shade_from_density_pass", True),
                "second_lookup": lambda: setattr(renderer, "shade_from_density_pass", False)}
    if choice == "march":
        if not hasattr(renderer, "use_kernel"):
            raise SystemExit("the run's renderer does not march an occupancy grid")
        return {"kernel": lambda: setattr(renderer, "use_kernel", True),
                "tensor": lambda: setattr(renderer, "use_kernel", False)}
    planes = [p for p in renderer.parameters() if p.dim() == 4]
    if not planes:
        raise SystemExit("the run's model has no plane levels to lay out")
    stored, plain = [p.data for p in planes], [p.data.contiguous() for p in planes]

    def use(data):
        for parameter, values in zip(planes, data):
            parameter.data = values

    return {"channels_last": lambda: use(stored), "plain": lambda: use(plain)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "bench_lego_fast_10min")
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--choice", choices=("shortcut", "layout", "march"), default="layout")
    args = parser.parse_args()
    fused.flush_denormals()  # as eval does
    loaded = load_run(args.run)
    options = settings(loaded, args.choice)
    test = loaded.dataset.split("test")
    indices = list(range(0, len(test), max(1, len(test) // args.views)))[:args.views]
    seconds = {name: [] for name in options}
    largest = 0.0
    render_view(loaded, test.cameras, indices[0], None)  # warm up
    for i in indices:
        outs = {}
        for name, put in options.items():
            put()
            start = time.perf_counter()
            outs[name] = render_view(loaded, test.cameras, i, None)
            seconds[name].append(time.perf_counter() - start)
        first, second = outs.values()
        largest = max(largest, float((first.rgb - second.rgb).abs().max()))
    median = {k: round(statistics.median(v), 3) for k, v in seconds.items()}
    default, other = median
    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "choice": args.choice, "views": len(indices),
              "resolution": [int(test.cameras.height[0]), int(test.cameras.width[0])],
              "seconds_per_view_median": median, "speedup": round(median[other] / median[default], 3),
              "max_abs_rgb_difference": largest}
    atomic_write_json(ROOT / "bench" / "results" / f"render_speed_{args.choice}.json", record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
