"""``vidnerf eval`` and ``vidnerf render-orbit``: render a trained run's test views or a novel orbit.

Images are rendered in chunks of rays (bounded memory at any resolution) without gradients. Depth maps are
``D = sum_i w_i t_i`` (camera z-depth), shown with the turbo colour map between the dataset's near and far.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, OrbitSpec, arc, captured_arc_deg, image_rays, orbit, orbit_from_cameras
from models import fused
from models.dynamic import canonical_renderer
from models.registry import build_model, deformation_models
from models.rendering import RenderOutput, render_chunked
from pipeline.datasets import Dataset, load_dataset
from pipeline.images import save_rgb
from pipeline.io import atomic_write_json
from pipeline.metrics import psnr
from pipeline.outputs import locked, remove_leftovers, staged_output
from pipeline.progress import progress
from pipeline.run import load_checkpoint, load_weights
from pipeline.train import TrainConfig, read_run_config, resolve_device

DEFAULT_CHUNK = 8192


@dataclass
class LoadedRun:
    config: TrainConfig
    dataset: Dataset
    model: torch.nn.Module
    device: torch.device
    step: int


def load_run(run: Path, device: str = "auto") -> LoadedRun:
    dev = resolve_device(device)
    config = read_run_config(run)
    if not (Path(run) / "checkpoint.pt").exists():
        load_checkpoint(Path(run), dev)  # its one-line error, before the dataset is read
    dataset = load_dataset(Path(config.data), config.downscale, config.background, config.holdout_times)
    if dev.type == "cpu":
        fused.flush_denormals()
    model = build_model(config.model_config, dataset.aabb).to(dev)
    state = load_checkpoint(Path(run), dev)
    load_weights(model, state["model"], Path(run))
    model.eval()
    return LoadedRun(config, dataset, model, dev, int(state["step"]))


def render_view(loaded: LoadedRun, cameras: Cameras, index: int, time_value: float | None = None,
                chunk: int = DEFAULT_CHUNK) -> RenderOutput:
    """One view at ``time_value``."""
    ds = loaded.dataset
    rays = image_rays(cameras, index, ds.near, ds.far, time_value).map(lambda t: t.to(loaded.device))
    out = render_chunked(loaded.model, rays, chunk, ds.background.to(loaded.device))
    return out.with_per_ray(out.rgb.cpu(), out.depth.cpu(), out.opacity.cpu(),
                            {k: v.cpu() for k, v in out.per_ray().items()})


def camera_motion(dataset: Dataset) -> dict:
    """How far the camera turns between consecutive training frames (in time order) around the scene box's
    centre: the parallax a monocular capture gets per frame (DyCheck's "teleporting cameras" test)."""
    from geometry import angular_steps_deg

    train = dataset.split("train")
    if train.times is None or len(train) < 2:
        return {}
    order = torch.argsort(train.times, stable=True)
    steps = angular_steps_deg(train.cameras.c2w[order].double(), dataset.aabb.mean(dim=0).double())
    return {"camera_step_deg_median": float(steps.median()), "camera_step_deg_mean": float(steps.mean()),
            "camera_span_deg": float(steps.sum()), "train_frames": len(train)}


def colorize_depth(depth: Tensor, near: float, far: float) -> Tensor:
    """``[H, W, 1]`` values (z-depth, a deformation's size) -> ``[H, W, 3]`` turbo colours (near = blue,
    far = red)."""
    from matplotlib import colormaps

    normalized = ((depth[..., 0] - near) / (far - near)).clamp(0, 1).numpy()
    return torch.from_numpy(colormaps["turbo"](normalized)[..., :3].astype(np.float32))


def ssim(prediction: Tensor, target: Tensor) -> float:
    """SSIM (11x11 Gaussian window) from kornia, on ``[H, W, 3]`` images in [0, 1]."""
    from kornia.metrics import ssim as kornia_ssim

    to_bchw = lambda x: x.permute(2, 0, 1)[None].float()  # noqa: E731
    return float(kornia_ssim(to_bchw(prediction), to_bchw(target), window_size=11).mean())


def require_run(run: Path) -> None:
    """Before a lock file is made in it: ``run`` must be a training run's folder."""
    if not (run / "config.json").is_file():
        raise InputError(f"{run} is not a training run (no config.json); train first (vidnerf train --out {run})")


def check_chunk(chunk: int) -> None:
    if chunk < 1:
        raise InputError(f"--chunk must be at least 1 ray, got {chunk}")


def evaluate(run: Path, split: str = "test", every: int = 1, device: str = "auto", chunk: int = DEFAULT_CHUNK,
             show_progress: bool = True) -> dict:
    """Render every ``every``-th image of ``split``; writes images and ``metrics.json`` to ``RUN/eval/<split>/``
    (built beside it and swapped in when complete: a failed evaluation keeps the previous one)."""
    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    check_chunk(chunk)
    resolve_device(device)
    require_run(Path(run))
    with locked(Path(run), "eval"):
        remove_leftovers(Path(run))
        loaded = load_run(run, device)
        data = loaded.dataset.split(split)
        with staged_output(Path(run) / "eval" / split, "eval", overwrite=True) as out:
            return _evaluate_into(out, loaded, data, split, every, chunk, show_progress)


def _evaluate_into(out: Path, loaded: LoadedRun, data, split: str, every: int, chunk: int,
                   show_progress: bool) -> dict:
    per_image, start = [], time.perf_counter()
    indices = list(range(0, len(data), every))
    for i in progress(indices, f"eval {split}", enabled=show_progress):
        result = render_view(loaded, data.cameras, i, None if data.times is None else float(data.times[i]), chunk)
        target = data.colors(i, loaded.dataset.background)
        name = data.names[i]
        save_rgb(out / f"{name}_rgb.png", result.rgb)
        save_rgb(out / f"{name}_depth.png", colorize_depth(result.depth, loaded.dataset.near, loaded.dataset.far))
        save_rgb(out / f"{name}_opacity.png", result.opacity.expand(*result.opacity.shape[:-1], 3))
        entry = {"name": name, "psnr": psnr(result.rgb, target), "ssim": ssim(result.rgb, target)}
        if data.times is not None:
            entry["time"] = float(data.times[i])
        per_image.append(entry)
    height, width = data.images.shape[1:3]
    metrics = {
        "split": split, "psnr": float(np.mean([e["psnr"] for e in per_image])),
        "ssim": float(np.mean([e["ssim"] for e in per_image])), "num_images": len(per_image),
        "every": every, "resolution": [int(width), int(height)], "step": loaded.step,
        "seconds_per_image": round((time.perf_counter() - start) / len(per_image), 3), "per_image": per_image,
    }
    if data.times is not None:  # dynamic data: how the error moves through the clip
        from pipeline.image_fit import plot_curves

        timed = sorted((e["time"], e["psnr"]) for e in per_image)
        plot_curves(out / "psnr_vs_time.png", {f"{loaded.config.model} ({split})": tuple(map(list, zip(*timed)))},
                    title=f"{split} PSNR over time", xlabel="time")
        metrics["psnr_vs_time"] = "psnr_vs_time.png"
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


@dataclass(frozen=True)
class OrbitConfig:
    frames: int = 120
    fps: int = 30
    radius: float | None = None
    elevation_deg: float | None = None
    time: float | None = None  # frozen time for dynamic models (default 0, the canonical time)
    scale: float = 1.0  # resolution relative to the training images
    time_sweep: bool = False  # dynamic: the camera circles while time runs 0 -> 1
    fixed_camera: int | None = None  # dynamic: training camera K stays put while time runs 0 -> 1
    canonical: bool = False  # deformation models: the canonical scene itself, no deformation applied
    full_circle: bool = False  # False: cameras that covered one side only (a handheld video) give a pan over it


def frame_times(config: OrbitConfig, dynamic: bool) -> list[float | None]:
    """The time of each rendered frame; refuses a sweep of a static model and times outside [0, 1]."""
    sweep = config.time_sweep or config.fixed_camera is not None
    if config.time is not None and not 0 <= config.time <= 1:
        raise InputError(f"--time must lie in [0, 1], got {config.time}")
    if sweep and not dynamic:
        raise InputError("--time-sweep and --fixed-camera need a dynamic model (fastdyn, tnerf, dnerf); this run "
                         "is static")
    if sweep and config.time is not None:
        raise InputError("--time freezes time; it cannot be combined with --time-sweep or --fixed-camera")
    if config.canonical and (sweep or config.time is not None):
        raise InputError("--canonical renders the canonical scene, which has no time; drop --time, --time-sweep "
                         "and --fixed-camera")
    if sweep:
        return [i / max(1, config.frames - 1) for i in range(config.frames)]
    if not dynamic:
        return [None] * config.frames
    return [0.0 if config.time is None else config.time] * config.frames


def output_stem(config: OrbitConfig) -> str:
    """``orbit`` (frozen time), ``orbit_sweep`` (time runs while circling), ``cameraK_sweep`` or
    ``orbit_canonical``."""
    if config.canonical:
        return "orbit_canonical"
    if config.fixed_camera is not None:
        return f"camera{config.fixed_camera}_sweep"
    return "orbit_sweep" if config.time_sweep else "orbit"


def orbit_cameras(loaded: LoadedRun, config: OrbitConfig) -> Cameras:
    train = loaded.dataset.split("train").cameras
    if config.fixed_camera is not None:
        if not 0 <= config.fixed_camera < len(train):
            raise InputError(f"--fixed-camera must index a training camera, 0..{len(train) - 1}; got "
                             f"{config.fixed_camera}")
        train = train.scaled(config.scale) if config.scale != 1 else train
        return train[[config.fixed_camera] * config.frames]
    spec = orbit_from_cameras(train.c2w)
    spec = OrbitSpec(spec.center, spec.radius if config.radius is None else config.radius, spec.up,
                     spec.elevation_deg if config.elevation_deg is None else config.elevation_deg)
    captured = None if config.full_circle else captured_arc_deg(train.c2w, spec)
    c2w = (orbit(spec, config.frames) if captured is None else arc(spec, config.frames, *captured)).float()
    K = train.K[0]
    s = config.scale
    width, height = int(train.width[0]), int(train.height[0])
    return Cameras.from_params(K[0, 0] * s, K[1, 1] * s, K[0, 2] * s, K[1, 2] * s, round(width * s),
                               round(height * s), c2w)


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import imageio.v3 as iio

    from pipeline.outputs import leftover_token

    tmp = path.with_name(f".{path.stem}.{leftover_token()}.tmp{path.suffix}")  # FFmpeg picks the format by suffix
    try:
        iio.imwrite(tmp, np.stack(frames), fps=fps, codec="libx264", quality=8, macro_block_size=1)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_deformation(run: Path, stem: str, magnitudes: list[Tensor], fps: int) -> dict:
    """``{stem}_deformation.mp4`` (+ frame-0 PNG): |dx| per pixel (weights-averaged, world units), turbo from 0
    to the largest value in the video (recorded in the summary as ``deformation_max``)."""
    top = max(float(m.max()) for m in magnitudes) or 1.0
    frames = [(colorize_depth(m, 0.0, top).numpy() * 255 + 0.5).astype(np.uint8) for m in magnitudes]
    _write_video(run / f"{stem}_deformation.mp4", frames, fps)
    save_rgb(run / f"{stem}_deformation_frame0.png", torch.from_numpy(frames[0].astype(np.float32) / 255))
    return {"deformation": str(run / f"{stem}_deformation.mp4"), "deformation_max": top}


def check_orbit(config: OrbitConfig) -> None:
    if config.frames < 1 or config.fps < 1 or not config.scale > 0:
        raise InputError("--frames and --fps must be at least 1 and --scale positive")
    if config.radius is not None and not (math.isfinite(config.radius) and config.radius > 0):
        raise InputError(f"--radius must be a positive distance, got {config.radius}; leave it out for the "
                         f"training cameras' mean distance")
    if config.elevation_deg is not None and not -90 < config.elevation_deg < 90:
        raise InputError(f"--elevation must lie strictly between -90 and 90 degrees, got {config.elevation_deg}")
    if config.time is not None and not 0 <= config.time <= 1:
        raise InputError(f"--time must lie in [0, 1], got {config.time}")


def render_orbit(run: Path, config: OrbitConfig, device: str = "auto", chunk: int = DEFAULT_CHUNK,
                 show_progress: bool = True) -> dict:
    check_orbit(config)
    check_chunk(chunk)
    resolve_device(device)
    require_run(Path(run))
    with locked(Path(run), "render-orbit"):
        remove_leftovers(Path(run))
        return _render_orbit_locked(Path(run), config, device, chunk, show_progress)


def _render_orbit_locked(run: Path, config: OrbitConfig, device: str, chunk: int, show_progress: bool) -> dict:
    loaded = load_run(run, device)
    spec = loaded.config.model_config.spec
    times = frame_times(config, spec.dynamic)
    if config.canonical and not spec.has_deformation:
        raise InputError(f"--canonical needs a deformation model ({', '.join(deformation_models())}); this run is "
                         f"{loaded.config.model}")
    cameras = orbit_cameras(loaded, config)
    if config.canonical:  # built once: an occupancy model's canonical renderer probes a grid of its own
        loaded = replace(loaded, model=canonical_renderer(loaded.model))
    to_uint8 = lambda x: (x.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)  # noqa: E731
    rgb_frames, depth_frames, deformation = [], [], []
    for i in progress(range(config.frames), "render-orbit", enabled=show_progress):
        result = render_view(loaded, cameras, i, times[i], chunk)
        rgb_frames.append(to_uint8(result.rgb))
        depth_frames.append(to_uint8(colorize_depth(result.depth, loaded.dataset.near, loaded.dataset.far)))
        if result.deformation_magnitude is not None:
            deformation.append(result.deformation_magnitude)
    run, stem = Path(run), output_stem(config)
    _write_video(run / f"{stem}.mp4", rgb_frames, config.fps)
    _write_video(run / f"{stem}_depth.mp4", depth_frames, config.fps)
    save_rgb(run / f"{stem}_frame0.png", torch.from_numpy(rgb_frames[0].astype(np.float32) / 255))
    summary = {"orbit": str(run / f"{stem}.mp4"), "depth": str(run / f"{stem}_depth.mp4"), "times": times,
               **asdict(config)}
    if deformation:  # deformation models: how far each pixel's surface moved from the canonical scene
        summary.update(_write_deformation(run, stem, deformation, config.fps))
    atomic_write_json(run / f"{stem}.json", summary)
    return summary
