"""Benchmark: Tancik et al.'s image-fitting setting on this machine, written to bench/results/image_fit.json.

512x512 natural photograph (scikit-image's astronaut), 4x256 ReLU MLP, 2000 full-batch Adam steps, trained on
even rows/columns, PSNR on the held-out pixels. Published (DIV2K, Tancik et al. 2020): positional encoding
24.95 dB, Gaussian Fourier features 25.57 dB, no encoding 19.32 dB. Also times bf16 against fp32 matmuls on a
short run. L = 7 because the held-out protocol's training grid (2-pixel spacing) has its Nyquist limit at L = 8.

    .venv/bin/python bench/image_fit.py [--steps 2000] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # bench/ is run as a script, not installed

from bench.cpu import cpu_record  # noqa: E402
from pipeline.image_fit import ImageFitConfig, fit_image  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402


def run(config: ImageFitConfig) -> dict:
    start = time.perf_counter()
    result = fit_image(config, show_progress=False)
    m = result.metrics
    return {
        "config": asdict(config),
        "psnr_test": round(m["psnr_test"], 3),
        "psnr_train": round(m["psnr_train"], 3),
        "train_seconds": m["seconds"],
        "wall_seconds": round(time.perf_counter() - start, 2),
        "steps_per_second": round(config.steps / m["seconds"], 3),
        "pixel_steps_per_second": round(config.steps * m["num_train_pixels"] / m["seconds"]),
        "params": m["params"],
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--image", default="skimage:astronaut")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--frequencies", type=int, nargs="+", default=[7])
    parser.add_argument("--out", type=Path, default=Path("bench/results/image_fit.json"))
    args = parser.parse_args()
    base = ImageFitConfig(image=args.image, size=512, layers=4, width=256, steps=args.steps, protocol="holdout")
    results = {"machine": {"cpu": cpu_record(), "threads": torch.get_num_threads(),
                           "torch": torch.__version__}, "runs": {}}
    precision_steps = min(300, args.steps)
    for precision in ("fp32", "bf16"):
        name = f"precision-{precision}-{precision_steps}steps"
        results["runs"][name] = run(ImageFitConfig(**{**asdict(base), "steps": precision_steps, "frequencies": 7,
                                                      "precision": precision}))
        print(name, results["runs"][name]["psnr_test"], results["runs"][name]["train_seconds"], flush=True)
        atomic_write_json(args.out, results)
    variants = {"none": {"encoding": "none"}, **{f"pe-L{L}": {"frequencies": L} for L in args.frequencies},
                "gauss": {"encoding": "gauss"}}
    for name, overrides in variants.items():
        results["runs"][name] = run(ImageFitConfig(**{**asdict(base), **overrides}))
        print(name, results["runs"][name]["psnr_test"], results["runs"][name]["train_seconds"], flush=True)
        atomic_write_json(args.out, results)


if __name__ == "__main__":
    main()
