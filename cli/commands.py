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
