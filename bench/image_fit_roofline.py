"""Benchmark: how close the image fit's training step comes to what this CPU's matmuls allow ->
bench/results/image_fit_roofline.json (issue 25: within 2x).

The setting is bench/image_fit.py's (512x512 astronaut, holdout protocol: 256x256 = 65,536 training pixels a
full-batch step, positional encoding L = 7, 4x256 ReLU MLP), at the precision ``fit-image`` picks here
(``--precision auto``: bf16 only where the CPU has it natively). The bound is the time of the step's matrix
products alone, each timed on its own at the shapes and precision the step uses: for every linear layer the
forward product ``[N, in] @ [in, out]``, the weight gradient ``[out, N] @ [N, in]`` and, except for the first
layer (its input, the encoding, needs no gradient), the input gradient ``[N, out] @ [out, in]``. The ratio is
the measured step time over that bound; everything else (ReLU, the loss, Adam, autograd) is the gap. For scale
the record also holds the rate of a 2048^3 product. A step is the same work at every step (the full batch), so
a short run gives the 2000-step run's ratio.

    .venv/bin/python bench/image_fit_roofline.py [--steps 40]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models.coordinate import CoordinateMLP  # noqa: E402
from models.encodings import make_encoding  # noqa: E402
from models.hardware import choose_precision  # noqa: E402
from pipeline.image_fit import ImageFitConfig, fit_image  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402


def layer_shapes(config: ImageFitConfig) -> list[tuple[int, int]]:
    """(in, out) of each linear layer of the network ``fit_image`` trains for ``config``, in order."""
    encoding = make_encoding(config.encoding, 2, config.frequencies, config.gauss_features, config.gauss_scale)
    model = CoordinateMLP(encoding, out_dim=3, width=config.width, depth=config.layers)
    return [(m.in_features, m.out_features) for m in model.modules() if isinstance(m, torch.nn.Linear)]


def step_products(pixels: int, shapes: list[tuple[int, int]]) -> list[tuple[int, int, int]]:
    """(m, k, n) of every matrix product of one training step (see the module docstring)."""
    products = []
    for index, (fan_in, fan_out) in enumerate(shapes):
        products.append((pixels, fan_in, fan_out))  # forward
        products.append((fan_out, pixels, fan_in))  # weight gradient
        if index > 0:
            products.append((pixels, fan_out, fan_in))  # input gradient
    return products


def time_product(m: int, k: int, n: int, dtype: torch.dtype, repeats: int) -> float:
    """Median seconds of one ``[m, k] @ [k, n]`` in ``dtype``."""
    a, b = torch.randn(m, k).to(dtype), torch.randn(k, n).to(dtype)
    torch.mm(a, b)
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="training steps timed (after the first, a warm-up)")
    parser.add_argument("--repeats", type=int, default=5, help="timings of each matrix product")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "image_fit_roofline.json")
    args = parser.parse_args()
    config = ImageFitConfig(image="skimage:astronaut", size=512, layers=4, width=256, steps=args.steps + 1,
                            protocol="holdout", frequencies=7, precision="auto", eval_every=10**6)
    precision, reason = choose_precision(config.precision)
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    pixels = (config.size // 2) ** 2
    shapes = layer_shapes(config)
    products = step_products(pixels, shapes)
    flops = sum(2 * m * k * n for m, k, n in products)
    bound = sum(time_product(m, k, n, dtype, args.repeats) for m, k, n in products)
    square = 2048  # for scale: the rate of a large square product, about the best this CPU's matmul does
    peak = 2 * square**3 / time_product(square, square, square, dtype, args.repeats)

    result = fit_image(config, show_progress=False)
    curve = {c["step"]: c["seconds"] for c in result.curve}  # step 1 and the last step are always in it
    step_seconds = (curve[config.steps] - curve[1]) / args.steps  # without the first step's warm-up
    record = {
        "cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
        "precision": precision, "precision_reason": reason, "config": asdict(config),
        "train_pixels": result.metrics["num_train_pixels"], "layers": shapes, "products_per_step": len(products),
        "matmul_gflop_per_step": round(flops / 1e9, 2),
        "matmul_bound_seconds_per_step": round(bound, 4),
        "matmul_gflops": round(flops / bound / 1e9, 1), f"square_{square}_gflops": round(peak / 1e9, 1),
        "measured_seconds_per_step": round(step_seconds, 4), "steps_timed": args.steps,
        "achieved_gflops": round(flops / step_seconds / 1e9, 1),
        "ratio_to_bound": round(step_seconds / bound, 3),
        "psnr_test_after": round(result.metrics["psnr_test"], 3),
    }
    if result.metrics["num_train_pixels"] != pixels:
        raise SystemExit(f"expected {pixels} training pixels, the fit had {result.metrics['num_train_pixels']}")
    atomic_write_json(args.out, record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
