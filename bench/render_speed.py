"""Benchmark: seconds to render a test view of a run under two settings of one speed choice, the same views
alternately -> bench/results/render_speed_<choice>.json.

- ``--choice shortcut``: the colour shaded from the density pass's features (``FastField.from_geometry``, the
  default) against a second full field query (``shade_from_density_pass = False``).
- ``--choice layout``: the plane levels stored channel-last (``models.planes.plane_parameter``, the default: the
  kernel reads them in place) against the plain layout (the kernel copies every level at every renderer forward).
- ``--choice march``: the compiled march (``models.fused.march``, the default on a CPU) against the tensor march.
- ``--choice refine``: each image marched through the grid refined for its time (``OccupancyRenderer.for_image``,
  the default) against the trained grid (``refine_images = False``).
- ``--choice chunk``: ``--chunk`` rays a renderer call (the default ``pipeline.loaded_run.DEFAULT_CHUNK``) against
  ``--other-chunk``.
- ``--choice rounds``: the kernel march's samples a ray a round (``round_samples``, the renderer's) against
  ``--other-rounds``.
- ``--choice predict``: kernel rounds ended ``predict_slack`` samples after the grid's densities predict a ray's
  stop (the renderer's, ``models.march.KernelSteps``) against ``--other-slack`` (-1: no prediction, each round
  keeps its ``round_samples``).
- ``--choice compiled``: a fast field's passes without gradients in the compiled kernels (``models.fused``'s
  ``plane_mlp`` and ``mlp``, ``FastField.compiled_passes``, the default) against torch's ops.
- ``--choice shade``: a render's samples shaded where their weight exceeds the renderer's ``shade_min_weight``
  (its ``early_stop``) against ``--other-shade`` (fewer samples shaded: not the same image).
- ``--choice steps``: a render's marching steps a grid cell (``OccupancyRenderer.render_steps_per_cell``, the
  run's) against ``--other-steps`` (not the same image: a finer step integrates the field more closely).

The largest difference between the two settings' images is recorded, and each setting's pooled PSNR on the views
rendered (against the split's images, on its background as eval scores them); only ``shade`` and ``steps`` may
differ.

    .venv/bin/python bench/render_speed.py --run runs/bench_lego_fast_10min --views 6 --choice layout
    .venv/bin/python bench/render_speed.py --run runs/bench_dynamic/fastdyn_lego --choice chunk --tag fastdyn_lego
    .venv/bin/python bench/render_speed.py --run runs/bench_lego_fast_10min_val-s25 --split val --choice shade
    .venv/bin/python bench/render_speed.py --run runs/bench_dynamic/fastdyn_lego_merge-s44 --choice steps --other-steps 2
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
from models.fast import set_compiled_passes  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.loaded_run import DEFAULT_CHUNK, load_run, render_view, time_of  # noqa: E402
from pipeline.metrics import mse, pooled_psnr  # noqa: E402


def settings(loaded, args) -> dict:
    """The two settings of ``args.choice`` (the default first), each a function that puts the model in it and
    returns the chunk to render with."""
    choice, renderer = args.choice, loaded.model

    def then_chunk(put, chunk: int = args.chunk):
        def setting() -> int:
            put()
            return chunk
        return setting

    if choice == "chunk":
        return {f"chunk_{args.chunk}": then_chunk(lambda: None),
                f"chunk_{args.other_chunk}": then_chunk(lambda: None, args.other_chunk)}
    if choice == "rounds":
        if not hasattr(renderer, "round_samples"):
            raise SystemExit("the run's renderer does not march in rounds")
        return {f"rounds_{samples}": then_chunk(lambda samples=samples: setattr(renderer, "round_samples", samples))
                for samples in (renderer.round_samples, args.other_rounds)}
    if choice == "predict":
        if not hasattr(renderer, "predict_slack"):
            raise SystemExit("the run's renderer does not predict where its rays stop")
        other = None if args.other_slack < 0 else args.other_slack
        return {f"slack_{slack}": then_chunk(lambda slack=slack: setattr(renderer, "predict_slack", slack))
                for slack in (renderer.predict_slack, other)}
    if choice == "shade":
        if not hasattr(renderer, "shade_min_weight"):
            raise SystemExit("the run's renderer does not shade by weight")
        return {f"shade_{weight:g}": then_chunk(lambda weight=weight: setattr(renderer, "shade_min_weight", weight))
                for weight in (renderer.shade_min_weight, args.other_shade)}
    if choice == "steps":
        if not hasattr(renderer, "render_steps_per_cell"):
            raise SystemExit("the run's renderer does not march an occupancy grid")
        return {f"steps_{steps:g}": then_chunk(lambda steps=steps: setattr(renderer, "render_steps_per_cell", steps))
                for steps in (renderer.render_steps_per_cell, args.other_steps)}
    return {name: then_chunk(put) for name, put in _model_settings(renderer, choice).items()}


def _model_settings(renderer, choice: str) -> dict:
    """``shortcut``, ``refine``, ``march`` and ``layout``: a function per setting that puts the model in it."""
    if choice == "shortcut":
        if not hasattr(renderer, "field") or not hasattr(renderer.field, "from_geometry"):
            raise SystemExit("the run's renderer's field has no from_geometry shortcut to compare")
        return {"shortcut": lambda: setattr(renderer, "shade_from_density_pass", True),
                "second_lookup": lambda: setattr(renderer, "shade_from_density_pass", False)}
    if choice == "refine":
        if not hasattr(renderer, "refine_images"):
            raise SystemExit("the run's renderer does not march an occupancy grid")
        return {"refined": lambda: setattr(renderer, "refine_images", True),
                "trained_grid": lambda: setattr(renderer, "refine_images", False)}
    if choice == "compiled":
        if not set_compiled_passes(renderer, True):
            raise SystemExit("the run's model has no fast field with compiled passes")
        return {"compiled": lambda: set_compiled_passes(renderer, True),
                "torch": lambda: set_compiled_passes(renderer, False)}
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
    parser.add_argument("--choice", default="layout",
                        choices=("shortcut", "layout", "march", "refine", "chunk", "rounds", "predict", "shade",
                                 "compiled", "steps"))
    parser.add_argument("--split", default="test", help="the views rendered (val for a choice that changes images)")
    parser.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="rays a renderer call")
    parser.add_argument("--other-chunk", type=int, default=4 * DEFAULT_CHUNK, help="--choice chunk: the other")
    parser.add_argument("--other-rounds", type=int, default=8, help="--choice rounds: the other samples a round")
    parser.add_argument("--other-slack", type=int, default=-1,
                        help="--choice predict: the other slack (-1: no prediction)")
    parser.add_argument("--other-shade", type=float, default=1e-3, help="--choice shade: the other least weight")
    parser.add_argument("--other-steps", type=float, default=2.0, help="--choice steps: the other steps a cell")
    parser.add_argument("--tag", default="", help="suffix of the result file")
    args = parser.parse_args()
    fused.flush_denormals()  # as eval does
    loaded = load_run(args.run)
    options = settings(loaded, args)
    views = loaded.dataset.split(args.split)
    indices = list(range(0, len(views), max(1, len(views) // args.views)))[:args.views]
    seconds, errors = {name: [] for name in options}, {name: [] for name in options}
    largest = 0.0
    render_view(loaded, views.cameras, indices[0], time_of(views, indices[0]))  # warm up
    for i in indices:
        outs, target = {}, views.colors(i, loaded.dataset.background)
        for name, put in options.items():
            chunk = put()
            start = time.perf_counter()
            outs[name] = render_view(loaded, views.cameras, i, time_of(views, i), chunk)
            seconds[name].append(time.perf_counter() - start)
            errors[name].append(mse(outs[name].rgb, target))
        first, second = outs.values()
        largest = max(largest, float((first.rgb - second.rgb).abs().max()))
    median = {k: round(statistics.median(v), 3) for k, v in seconds.items()}
    default, other = median
    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "choice": args.choice, "split": args.split, "views": len(indices),
              "step": loaded.step,
              "resolution": [int(views.cameras.height[0]), int(views.cameras.width[0])],
              "seconds_per_view_median": median, "speedup": round(median[other] / median[default], 3),
              "max_abs_rgb_difference": largest,
              "psnr_pooled": {k: round(pooled_psnr(v), 4) for k, v in errors.items()}}
    suffix = f"_{args.tag}" if args.tag else ""
    atomic_write_json(ROOT / "bench" / "results" / f"render_speed_{args.choice}{suffix}.json", record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
