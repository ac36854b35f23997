"""Subcommands that make data and run the studies: ``synth``, ``ingest``, ``demo``, ``fit-image``,
``ablate-image``, ``study-static`` and the reports. Each ``add_*`` declares flags and binds ``run``, which calls
one pipeline or study function."""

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
        from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset

        config = SyntheticConfig(num_frames=args.frames, width=args.width, height=args.height, dynamic=not args.static)
        path = make_synthetic_dataset(config, args.out, overwrite=args.overwrite, show_progress=not args.quiet)
        return f"wrote {path} ({config.num_frames} frames, {config.width}x{config.height}) and its cameras"

    p.set_defaults(run=run)


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the product's main flow on the embedded synthetic video (no arguments needed)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--minutes", type=float, default=2.0, help="training time")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo in --out")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from pipeline.demo import run_demo

        return run_demo(args.out, show_progress=not args.quiet, minutes=args.minutes, overwrite=args.overwrite)

    p.set_defaults(run=run)


def add_ingest(sub) -> None:
    p = sub.add_parser("ingest", help="video or image folder -> posed dataset (frames, pycolmap SfM, normalisation)")
    p.add_argument("source", type=Path, metavar="INPUT", help="a video file (mp4, mov, avi, ...) or a folder of images")
    p.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    p.add_argument("--max-frames", type=int, default=150, help="frames to keep, spread evenly in time")
    p.add_argument("--fps", type=float, default=None, help="videos: consider at most this many frames per second")
    p.add_argument("--max-size", type=int, default=1024, help="long side of the SfM and dataset images, in pixels")
    p.add_argument("--masks", default=None,
                   help="folder of per-frame masks whose non-zero pixels (moving objects) are kept out of SfM; "
                        "named by frame number (00012.png) or like the source images")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL",
                   help="SIMPLE_RADIAL (default: one focal, one radial term), OPENCV (fx, fy, k1 k2 p1 p2: wide or "
                        "unusual lenses), PINHOLE, SIMPLE_PINHOLE")
    p.add_argument("--matcher", default="auto", help="auto (sequential for videos and large folders), sequential, "
                                                     "exhaustive")
    p.add_argument("--mapper", default="incremental", help="incremental (default) or global")
    p.add_argument("--max-features", type=int, default=4096, help="SIFT features per image")
    p.add_argument("--seed", type=int, default=0, help="SfM's random seed (the same input and seed give the same "
                                                       "cameras)")
    p.add_argument("--nondeterministic", action="store_true",
                   help="SIFT and mapping on all cores: cameras differ from run to run")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        import sys

        from pipeline.ingest.ingest import IngestConfig, ingest
        from pipeline.ingest.sfm import SfmConfig

        sfm = SfmConfig(camera_model=args.camera_model, matcher=args.matcher, mapper=args.mapper,
                        max_features=args.max_features, seed=args.seed, deterministic=not args.nondeterministic)
        config = IngestConfig(max_frames=args.max_frames, fps=args.fps, max_size=args.max_size,
                              masks=None if args.masks is None else str(args.masks), sfm=sfm)
        report = ingest(args.source, args.out, config, overwrite=args.overwrite, show_progress=not args.quiet)
        for warning in report["warnings"]:
            print(f"vidnerf ingest: warning: {warning}", file=sys.stderr)
        return (f"{args.out}: {report['frames_registered']}/{report['frames_extracted']} frames registered, "
                f"{report['num_points3D']} points, reprojection error {report['mean_reprojection_error']:.2f} px, "
                f"{report['seconds']['total']:.0f} s; train with: vidnerf train --data {args.out}")

    p.set_defaults(run=run)


REGISTRY = [add_synth, add_ingest, add_demo]


def add_fit_image(sub) -> None:
    p = sub.add_parser("fit-image", help="fit one image with a coordinate MLP (positional encoding study)")
    p.add_argument("image", help="image path, or skimage:NAME for a photo shipped with scikit-image")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--encoding", choices=["none", "pe", "gauss"], default="pe")
    p.add_argument("--frequencies", "-L", type=int, default=7,
                   help="L for --encoding pe (7 suits 512 px; halve the size, subtract 1)")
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
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                   help="bf16: bfloat16 matmuls with fp32 weights (2.5x faster on CPUs with native bf16: AVX-512 "
                        "BF16, AMX; several times slower where it is emulated); auto (default): bf16 only there")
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
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                   help="as fit-image's (auto: bf16 only on a CPU with native bf16)")
    p.add_argument("--report-only", action="store_true", help="regenerate README.md from existing runs")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from studies.image_fit.report import write_report
        from studies.image_fit.study import run_study

        if args.report_only:
            return f"wrote {write_report(args.images, args.out)}"
        return f"wrote {run_study(args.images, args.out, args.size, args.steps, args.precision, not args.quiet)}"

    p.set_defaults(run=run)


REGISTRY.append(add_ablate_image)


def add_study_static(sub) -> None:
    p = sub.add_parser("study-static", help="run the static NeRF ablations on lego and write the report")
    p.add_argument("--data", type=Path, default=Path("../shared/data/nerf_synthetic/lego"))
    p.add_argument("--out", type=Path, default=Path("reports/static_nerf"))
    p.add_argument("--minutes", type=float, default=5.0, help="training budget of each nerf ablation run")
    p.add_argument("--fast-minutes", type=float, default=2.0, help="training budget of each fast ablation run")
    p.add_argument("--downscale", type=int, default=4, help="4: lego at 100x100")
    p.add_argument("--every", type=int, default=8, help="evaluate every K-th test view")
    p.add_argument("--only", nargs="*", default=None, help="run only these ablations")
    p.add_argument("--report-only", action="store_true", help="regenerate README.md from existing runs")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from studies.static_nerf.report import write_report
        from studies.static_nerf.study import run_study

        if args.report_only:
            return f"wrote {write_report(args.out)}"
        minutes = {"nerf": args.minutes, "fast": args.fast_minutes}
        return run_study(args.data, args.out, minutes, args.downscale, args.every, args.only, not args.quiet)

    p.set_defaults(run=run)


REGISTRY.append(add_study_static)


def add_report_dynamic(sub) -> None:
    p = sub.add_parser("report-dynamic", help="write reports/dynamic/README.md from the dynamic benchmark results")
    p.add_argument("--out", type=Path, default=Path("reports/dynamic"))

    def run(args: argparse.Namespace) -> str:
        from studies.dynamic.report import write_report

        return f"wrote {write_report(args.out)}"

    p.set_defaults(run=run)


REGISTRY.append(add_report_dynamic)


def add_report_decomposition(sub) -> None:
    p = sub.add_parser("report-decomposition",
                       help="write reports/decomposition/README.md from bench/decomposition.py's results")
    p.add_argument("--out", type=Path, default=Path("reports/decomposition"))

    def run(args: argparse.Namespace) -> str:
        from studies.decomposition.report import write_report

        return f"wrote {write_report(args.out)}"

    p.set_defaults(run=run)


REGISTRY.append(add_report_decomposition)
