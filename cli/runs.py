"""Subcommands on a training run: ``train``, ``eval``, ``render-orbit``, ``view``, ``export``. Each ``add_*``
declares flags and binds ``run``, which calls one pipeline function."""

from __future__ import annotations

import argparse
from pathlib import Path

REGISTRY = []


# train flags whose default is None here: whether the user named them matters (--resume refuses contradictions)
TRAIN_FLAGS = ("data", "model", "preset", "steps", "max_minutes", "batch_rays", "lr", "lr_final", "seed", "device",
               "downscale", "background", "holdout_times", "holdout_ends", "error_sampling", "checkpoint_every",
               "checkpoint_minutes", "log_every")


def add_train(sub) -> None:
    p = sub.add_parser("train", help="train a radiance field on a posed dataset (Blender, nerfstudio, npz)")
    p.add_argument("--data", default=None, help="dataset folder or .npz (with --resume: the run's own)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<dataset name>)")
    _add_training_settings(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in --out (the old one is kept until the new one's first checkpoint)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--view", action="store_true",
                   help="serve the web viewer (vidnerf view) while training: a camera at rest is rendered again "
                        "from the latest weights, at the width that renders in about 1.5 s, rendering kept to 5%% "
                        "of the time (a camera move's 64-pixel preview comes at once)")
    p.add_argument("--view-port", type=int, default=8080, help="the viewer's port with --view (0: any free port)")
    p.add_argument("--nproc", type=int, default=None, metavar="N",
                   help="train with N processes on this machine (torchrun --standalone --nproc-per-node N; "
                        "--batch-rays is the total over them, see docs/DISTRIBUTED.md)")
    p.set_defaults(run=_run_train)


def _add_training_settings(p) -> None:
    """The flags of what is trained (TRAIN_FLAGS beyond --data): the model, the budget, the schedule, the data's
    handling and the checkpoints."""
    from models.registry import help_text

    p.add_argument("--model", default=None, help=f"default fast. {help_text()}")
    p.add_argument("--preset", default=None, help="a preset of the model (see --model)")
    p.add_argument("--steps", type=int, default=None, help="total steps (default 20000; with --resume: the run's, "
                                                           "a larger value extends it)")
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this much training time in all")
    p.add_argument("--batch-rays", type=int, default=None, help="default: the preset's (nerf 1024, fast 4096)")
    p.add_argument("--lr", type=float, default=None, help="default: the preset's (nerf 5e-4, fast 1e-2)")
    p.add_argument("--lr-final", type=float, default=None, help="default: the preset's (a tenth of --lr)")
    p.add_argument("--seed", type=int, default=None, help="default 0")
    p.add_argument("--device", default=None, choices=["auto", "cpu", "cuda"], help="default auto")
    p.add_argument("--downscale", type=int, default=None, help="integer factor (default 1)")
    p.add_argument("--background", default=None, choices=["auto", "white", "black"], help="default auto")
    p.add_argument("--holdout-times", type=int, default=None, metavar="K",
                   help="dynamic data: hold every K-th training frame (in time order) out of training, as the "
                        "split 'heldout_times' (time interpolation: vidnerf eval RUN --split heldout_times)")
    p.add_argument("--holdout-ends", action="store_true", default=None,
                   help="dynamic data: hold the first and last training frames out too, into 'heldout_times' "
                        "(times one frame beyond the trained ones, as a video's last test frame is)")
    p.add_argument("--error-sampling", type=float, default=None, metavar="SHARE",
                   help="draw this share of each batch where the model is still most wrong (a per-tile error map "
                        "of the training images, as instant-ngp), the rest uniformly; default: the preset's")
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints (default 500)")
    p.add_argument("--checkpoint-minutes", type=float, default=None,
                   help="minutes of training between checkpoints, whichever comes first (default 2)")
    p.add_argument("--log-every", type=int, default=None, help="steps between train_log.jsonl lines (default 25)")


def _run_train(args: argparse.Namespace) -> str | None:
    """``vidnerf train``: the config from the flags the user named, then one process or torchrun."""
    import os

    from geometry.errors import InputError
    from pipeline.train import TrainConfig, train

    given = {name: getattr(args, name) for name in TRAIN_FLAGS if getattr(args, name) is not None}
    if "data" not in given and not (args.resume and args.out):
        raise InputError("train needs --data DATASET (with --resume, --out RUN is enough)")
    out = args.out or Path("runs") / Path(given["data"]).resolve().stem
    # the CLI's default model is fast; with --resume and no --data, train() takes the run's own data
    config = TrainConfig(**{"model": "fast", "data": "", **given})
    if args.nproc is not None and args.nproc != 1:
        from cli.launch import train_through_torchrun

        return train_through_torchrun(args, config, TRAIN_FLAGS)
    view = None
    if args.view:
        view = {"port": args.view_port,
                "announce": lambda url: print(f"vidnerf train: viewer at {url} (ssh -L to reach it from elsewhere)",
                                              flush=True)}
    s = train(config, out, resume=args.resume, overwrite=args.overwrite, show_progress=not args.quiet,
              given=set(given), view=view)
    if int(os.environ.get("RANK", "0")) > 0:
        return None  # under torchrun, rank 0 says how training went
    return (f"{s['run']}: step {s['step']}, {s['seconds']} s, last batch PSNR {s['last_psnr']:.2f} dB, "
            f"{s['rays_per_second']} rays/s")


def add_eval(sub) -> None:
    p = sub.add_parser("eval", help="render a split of a trained run; PSNR, SSIM, RGB/depth/opacity images")
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--split", default="test")
    p.add_argument("--every", type=int, default=1, help="evaluate every K-th image")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--chunk", type=int, default=8192, help="rays per rendering chunk (memory bound)")
    p.add_argument("--mask-threshold", type=float, default=0.5,
                   help="decomp: a pixel is dynamic where its mask exceeds this (mask_iou, mask_f1 against masks/)")
    p.add_argument("--hold-times", action="store_true",
                   help="dynamic: render a view before the first or after the last training time at the nearest "
                        "trained time, the scene as last seen (default: at its own time, as the field extrapolates)")
    p.add_argument("--render-steps-per-cell", type=float, default=None, metavar="S",
                   help="occupancy models: march S steps a grid cell (default: the run's setting; finer is slower "
                        "and closer to the field's integral)")
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str | None:
        from pipeline.evaluate import evaluate

        m = evaluate(args.run_dir, args.split, args.every, args.device, args.chunk, show_progress=not args.quiet,
                     mask_threshold=args.mask_threshold, hold_times=args.hold_times,
                     render_steps_per_cell=args.render_steps_per_cell)
        if not m:
            return None  # under torchrun, rank 0 says how evaluation went
        layers = "".join(f", {label} {m[key]:{fmt}}" for key, label, fmt in (
            ("mask_iou", "mask IoU", ".3f"), ("static_psnr", "static layer PSNR", ".2f")) if m.get(key) is not None)
        return (f"{args.run_dir}/eval/{m['split']}: PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} over "
                f"{m['num_images']} images ({m['resolution'][0]}x{m['resolution'][1]}, every {m['every']}){layers}")

    p.set_defaults(run=run)


def add_render_orbit(sub) -> None:
    p = sub.add_parser("render-orbit", help="render an orbit video (RGB and depth) of a trained run: a full circle, "
                                            "or a pan over the captured arc when the cameras saw one side only")
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--radius", type=float, default=None, help="default: the training cameras' mean distance")
    p.add_argument("--elevation", type=float, default=None, help="degrees; default: the training cameras' mean")
    p.add_argument("--time", type=float, default=None,
                   help="frozen time in [0, 1] for dynamic models (default 0); writes orbit.mp4")
    p.add_argument("--time-sweep", action="store_true",
                   help="dynamic models: time runs 0 -> 1 while the camera circles (orbit_sweep.mp4)")
    p.add_argument("--fixed-camera", type=int, default=None, metavar="K",
                   help="dynamic models: training camera K stays put while time runs 0 -> 1 (cameraK_sweep.mp4)")
    p.add_argument("--canonical", action="store_true",
                   help="dnerf: render the canonical scene itself, no deformation (orbit_canonical.mp4)")
    p.add_argument("--layer", default="full",
                   help="full (default); decomp: static (what moves removed) or dynamic (what moves alone); "
                        "fastdyn: static is its space-only render")
    p.add_argument("--scale", type=float, default=1.0, help="resolution relative to the training images")
    p.add_argument("--full-circle", action="store_true",
                   help="circle all the way round even when the training cameras covered one side only")
    p.add_argument("--start-azimuth", type=float, default=None, metavar="DEG",
                   help="a full circle starting at this azimuth (degrees around the orbit's up axis)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--chunk", type=int, default=8192)
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str | None:
        from pipeline.render import OrbitConfig, render_orbit

        config = OrbitConfig(frames=args.frames, fps=args.fps, radius=args.radius, elevation_deg=args.elevation,
                             time=args.time, scale=args.scale, time_sweep=args.time_sweep,
                             fixed_camera=args.fixed_camera, canonical=args.canonical, full_circle=args.full_circle,
                             layer=args.layer, start_azimuth_deg=args.start_azimuth)
        s = render_orbit(args.run_dir, config, args.device, args.chunk, show_progress=not args.quiet)
        if not s:
            return None  # under torchrun, rank 0 says where the videos went
        deformation = f"\ndeformation video: {s['deformation']}" if "deformation" in s else ""
        return f"orbit video: {s['orbit']}\ndepth video: {s['depth']}{deformation}"

    p.set_defaults(run=run)


REGISTRY.extend([add_train, add_eval, add_render_orbit])


def add_view(sub) -> None:
    p = sub.add_parser("view", help="a live web viewer of a trained run (viser): the scene and its cameras in 3D, "
                                    "a render of the browser's camera, time and layer controls")
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--port", type=int, default=8080, help="default 8080; 0: any free port")
    p.add_argument("--host", default="127.0.0.1",
                   help="default 127.0.0.1 (this machine only; from another one: ssh -L 8080:127.0.0.1:8080 HOST, "
                        "then open http://127.0.0.1:8080 there)")
    p.add_argument("--allow-remote", action="store_true", help="let a --host other than this machine's serve it")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--chunk", type=int, default=8192)

    def run(args: argparse.Namespace) -> str:
        from pipeline.viewer import open_viewer, serve_until_stopped

        viewer = open_viewer(args.run_dir, args.host, args.port, args.allow_remote, args.device, args.chunk)
        print(f"vidnerf view: {viewer.url} (Ctrl-C stops it)", flush=True)
        serve_until_stopped(viewer)
        return "viewer stopped"

    p.set_defaults(run=run)


REGISTRY.append(add_view)


def add_export(sub) -> None:
    p = sub.add_parser("export", help="a trained run as 3D files (open3d): mesh, point cloud, dynamic point "
                                      "clouds over time, camera frustums")
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--out", type=Path, required=True, help="folder to write (PLY files and export.json)")
    p.add_argument("--what", nargs="+", default=["mesh", "points", "cameras"],
                   help="any of: mesh (the static scene, coloured), points (coloured point cloud with normals), "
                        "dynamic (one point cloud per time of what moves), cameras (frustums)")
    p.add_argument("--method", default="tsdf", choices=["tsdf", "density"],
                   help="mesh: TSDF fusion of rendered depth from the training cameras, or marching cubes of the "
                        "density")
    p.add_argument("--depth", default="median", choices=["median", "expected"],
                   help="a pixel's depth for the mesh and points: where its opacity reaches 1/2, or the expected "
                        "depth (which a faint layer in front of a surface pulls forward)")
    p.add_argument("--voxels", type=int, default=256, help="mesh voxels along the scene box's longest side")
    p.add_argument("--every", type=int, default=1, help="use every K-th training camera for the mesh and points")
    p.add_argument("--scale", type=float, default=1.0, help="render resolution relative to the training images")
    p.add_argument("--times", type=int, default=8, help="dynamic: point clouds at this many times in [0, 1]")
    p.add_argument("--opacity-threshold", type=float, default=0.5, help="a pixel is a surface where its opacity "
                                                                       "exceeds this")
    p.add_argument("--max-points", type=int, default=1_000_000)
    p.add_argument("--colmap-frame", action="store_true",
                   help="write in COLMAP's frame (sparse/0 of an ingested dataset), not the normalised one")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--chunk", type=int, default=8192)
    p.add_argument("--quiet", action="store_true")

    def run(args: argparse.Namespace) -> str:
        from pipeline.export import ExportConfig, export

        config = ExportConfig(what=tuple(args.what), method=args.method, depth=args.depth, every=args.every,
                              scale=args.scale,
                              voxels=args.voxels, opacity_threshold=args.opacity_threshold, times=args.times,
                              max_points=args.max_points, colmap_frame=args.colmap_frame)
        s = export(args.run_dir, args.out, config, overwrite=args.overwrite, device=args.device, chunk=args.chunk,
                   show_progress=not args.quiet)
        files = s["files"]
        parts = [f"mesh.ply ({files['mesh']['vertices']} vertices)" if "mesh" in files else "",
                 f"points.ply ({files['points']['points']} points)" if "points" in files else "",
                 f"{len(files['dynamic']['files'])} dynamic point clouds" if "dynamic" in files else "",
                 "cameras.ply" if "cameras" in files else ""]
        return f"{args.out}: {', '.join(p for p in parts if p)} ({s['layer']} layer, {s['seconds']['total']:.0f} s)"

    p.set_defaults(run=run)


REGISTRY.append(add_export)
