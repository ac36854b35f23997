"""Subcommand definitions. Each ``add_*`` declares flags and binds ``run``, which calls one pipeline function."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_synth(sub) -> None:
    p = sub.add_parser("synth", help="render the project's synthetic monocular video with ground-truth cameras")
    p.add_argument("--out", type=Path, required=True, help="output folder (video.mp4, images/, transforms.json)")
    p.add_argument("--static", action="store_true", help="no moving object (default: one sphere moves)")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    def run(args: argparse.Namespace) -> str:
        from pipeline.synthetic import SyntheticConfig, make_synthetic_dataset

        config = SyntheticConfig(num_frames=args.frames, width=args.width, height=args.height, dynamic=not args.static)
        path = make_synthetic_dataset(config, args.out, overwrite=args.overwrite, show_progress=not args.quiet)
        return f"wrote {path} ({config.num_frames} frames, {config.width}x{config.height}) and its cameras"

    p.set_defaults(run=run)


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the product's main flow on the embedded synthetic video (no arguments needed)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from pipeline.demo import run_demo

        return run_demo(args.out, show_progress=not args.quiet)

    p.set_defaults(run=run)


REGISTRY = [add_synth, add_demo]


def add_fit_image(sub) -> None:
    p = sub.add_parser("fit-image", help="fit one image with a coordinate MLP (positional encoding study)")
    p.add_argument("image", help="image path, or skimage:NAME for a photo shipped with scikit-image")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--encoding", choices=["none", "pe", "gauss"], default="pe")
    p.add_argument("--frequencies", "-L", type=int, default=10, help="L for --encoding pe")
    p.add_argument("--layers", type=int, default=4, help="hidden layers")
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--size", type=int, default=512, help="resize so the longer side is this many pixels")
    p.add_argument("--protocol", choices=["all", "holdout"], default="holdout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gauss-features", type=int, default=256)
    p.add_argument("--gauss-scale", type=float, default=5.0,
                   help="std of the random frequencies in cycles per unit (5 here = Tancik's 10 on [0, 1])")
    p.add_argument("--precision", choices=["bf16", "fp32"], default="bf16",
                   help="bf16: bfloat16 matmuls with fp32 weights (about 2x faster on CPUs with AVX-512/AMX)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from pipeline.image_fit import ImageFitConfig, run_fit_image

        config = ImageFitConfig(
            image=args.image, encoding=args.encoding, frequencies=args.frequencies, layers=args.layers,
            width=args.width, steps=args.steps, lr=args.lr, size=args.size, protocol=args.protocol, seed=args.seed,
            gauss_features=args.gauss_features, gauss_scale=args.gauss_scale, precision=args.precision,
        )
        return run_fit_image(config, args.out, overwrite=args.overwrite, show_progress=not args.quiet)

    p.set_defaults(run=run)


REGISTRY.append(add_fit_image)


def add_ablate_image(sub) -> None:
    p = sub.add_parser("ablate-image", help="run the image-fitting study (encoding, L, depth, width) and its report")
    p.add_argument("images", nargs="+", help="image paths or skimage:NAME")
    p.add_argument("--out", type=Path, default=Path("reports/image_fit"))
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    p.add_argument("--report-only", action="store_true", help="regenerate README.md from existing runs")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from pipeline.image_ablation import run_study, write_report

        if args.report_only:
            return f"wrote {write_report(args.images, args.out)}"
        return f"wrote {run_study(args.images, args.out, args.size, args.steps, args.precision, not args.quiet)}"

    p.set_defaults(run=run)


REGISTRY.append(add_ablate_image)
