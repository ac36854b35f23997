"""``vidnerf render-orbit``: videos of a trained run from a novel camera path (an orbit, or a pan over the captured
arc), at a frozen time, while time runs, or from a fixed training camera; depth (and, for deformation models,
the deformation's size) beside every RGB video. Frames are rendered in chunks without gradients, as ``eval``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, OrbitSpec, arc, captured_arc_deg, orbit, orbit_from_cameras
from geometry.errors import require_choice
from models.dynamic import canonical_renderer
from models.layers import LAYERS, layer_renderer, layers_of
from models.registry import deformation_models
from pipeline.data.images import save_rgb
from pipeline.distributed import Rendezvous
from pipeline.io import atomic_write_json
from pipeline.loaded_run import (
    DEFAULT_CHUNK,
    LoadedRun,
    colorize_depth,
    on_every_rank,
    render_view,
    run_for_rendering,
    shared_run,
)
from pipeline.progress import progress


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
    layer: str = "full"  # decomp: full, static (what moves removed) or dynamic (what moves alone)
    start_azimuth_deg: float | None = None  # a full circle starting there (the viewer's "render orbit here")


def frame_times(config: OrbitConfig, dynamic: bool) -> list[float | None]:
    """The time of each rendered frame; refuses a sweep of a static model (``check_orbit`` refused times
    outside [0, 1])."""
    sweep = config.time_sweep or config.fixed_camera is not None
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
    ``orbit_canonical``; a layer other than ``full`` adds ``_static`` or ``_dynamic``."""
    suffix = "" if config.layer == "full" else f"_{config.layer}"
    if config.canonical:
        return "orbit_canonical"
    if config.fixed_camera is not None:
        return f"camera{config.fixed_camera}_sweep{suffix}"
    return ("orbit_sweep" if config.time_sweep else "orbit") + suffix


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
    if config.start_azimuth_deg is not None:
        c2w = orbit(spec, config.frames, config.start_azimuth_deg).float()
    else:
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
    if config.start_azimuth_deg is not None and not math.isfinite(config.start_azimuth_deg):
        raise InputError(f"--start-azimuth must be a finite angle in degrees, got {config.start_azimuth_deg}")
    if config.time is not None and not 0 <= config.time <= 1:
        raise InputError(f"--time must lie in [0, 1], got {config.time}")
    require_choice("--layer", config.layer, LAYERS)


def render_orbit(run: Path, config: OrbitConfig, device: str = "auto", chunk: int = DEFAULT_CHUNK,
                 show_progress: bool = True) -> dict:
    """Render the orbit's videos into ``run``. Under torchrun the ranks take turns at the frames and rank 0
    writes the videos (:func:`pipeline.loaded_run.on_every_rank`): the same files as one process."""
    check_orbit(config)

    def main(rendezvous: Rendezvous) -> dict:
        with run_for_rendering(run, "render-orbit", device, chunk) as loaded:
            plan = _orbit_plan(loaded, config)  # its errors before the other ranks start
            rendezvous.start(shared_run(loaded))
            return _write_orbit(Path(run), config, plan.times, _frames(plan, chunk, rendezvous, show_progress))

    def follow(loaded: LoadedRun, rendezvous: Rendezvous) -> None:
        for _ in _frames(_orbit_plan(loaded, config), chunk, rendezvous, False):
            pass

    return on_every_rank("render-orbit", device, main, follow)


@dataclass
class OrbitPlan:
    loaded: LoadedRun  # its model the renderer of the asked layer (or of the canonical scene)
    cameras: Cameras
    times: list[float | None]


def _orbit_plan(loaded: LoadedRun, config: OrbitConfig) -> OrbitPlan:
    spec = loaded.config.model_config.spec
    times = frame_times(config, spec.dynamic)
    if config.canonical and not spec.has_deformation:
        raise InputError(f"--canonical needs a deformation model ({', '.join(deformation_models())}); this run is "
                         f"{loaded.config.model}")
    cameras = orbit_cameras(loaded, config)
    if config.canonical:  # built once: an occupancy model's canonical renderer probes a grid of its own
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)  # at the same jittered points on every rank and in every render
            loaded = replace(loaded, model=canonical_renderer(loaded.model))
    if config.layer != "full":
        if config.canonical:
            raise InputError("--canonical and --layer cannot be combined")
        if config.layer not in layers_of(loaded.model):
            raise InputError(f"--layer {config.layer} needs a decomposition run (--model decomp); this run is "
                             f"{loaded.config.model}, which has only the full render")
        loaded = replace(loaded, model=layer_renderer(loaded.model, config.layer))
    return OrbitPlan(loaded, cameras, times)


def _frames(plan: OrbitPlan, chunk: int, rendezvous: Rendezvous, show_progress: bool
            ) -> Iterator[tuple[np.ndarray, np.ndarray, Tensor | None]]:
    """Each frame's RGB and depth ``[H, W, 3]`` uint8 and its deformation magnitude, in order, on rank 0 (the ranks
    take turns); every rank must iterate it to the end."""
    loaded = plan.loaded
    to_uint8 = lambda x: (x.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)  # noqa: E731

    def one_frame(i: int) -> tuple[np.ndarray, np.ndarray, Tensor | None]:
        result = render_view(loaded, plan.cameras, i, plan.times[i], chunk)
        depth = colorize_depth(result.depth, loaded.dataset.near, loaded.dataset.far)
        return to_uint8(result.rgb), to_uint8(depth), result.deformation_magnitude

    frames = list(range(len(plan.times)))
    yield from progress(rendezvous.in_turns(frames, one_frame), "render-orbit", enabled=show_progress,
                        total=len(frames))


def _write_orbit(run: Path, config: OrbitConfig, times: list[float | None],
                 frames: Iterator[tuple[np.ndarray, np.ndarray, Tensor | None]]) -> dict:
    rgb_frames, depth_frames, deformation = [], [], []
    for rgb, depth, magnitude in frames:
        rgb_frames.append(rgb)
        depth_frames.append(depth)
        if magnitude is not None:
            deformation.append(magnitude)
    stem = output_stem(config)
    _write_video(run / f"{stem}.mp4", rgb_frames, config.fps)
    _write_video(run / f"{stem}_depth.mp4", depth_frames, config.fps)
    save_rgb(run / f"{stem}_frame0.png", torch.from_numpy(rgb_frames[0].astype(np.float32) / 255))
    summary = {"orbit": str(run / f"{stem}.mp4"), "depth": str(run / f"{stem}_depth.mp4"), "times": times,
               **asdict(config)}
    if deformation:  # deformation models: how far each pixel's surface moved from the canonical scene
        summary.update(_write_deformation(run, stem, deformation, config.fps))
    atomic_write_json(run / f"{stem}.json", summary)
    return summary
