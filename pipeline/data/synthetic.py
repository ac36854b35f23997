"""The project's own synthetic monocular videos, ray traced analytically with the geometry core.

A textured ground square and spheres under fixed Lambertian lighting (view-independent, so a radiance field
can fit it exactly), seen by one camera sweeping an arc around the scene. In the dynamic variant one sphere
moves over time. Every frame comes with its exact camera and depth, so ingestion, training and rendering can
be scored against ground truth. World axes: z up; the scene sits in roughly [-2, 2]^2 x [0, 1.5].
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, OrbitSpec, RayBundle, image_rays, opencv_to_opengl_c2w, spiral
from pipeline.io import atomic_write_json
from pipeline.outputs import check_output, staged_output
from pipeline.progress import progress

GROUND_HALF_SIZE = 3.0
SKY = (1.0, 1.0, 1.0)  # white, so a bounded field composited over white reproduces it exactly
SCENE_AABB = ((-3.0, -3.0, -0.05), (3.0, 3.0, 1.6))  # ground square and every sphere, moving one included
LIGHT = (0.4, 0.3, 1.0)


@dataclass(frozen=True)
class SyntheticConfig:
    num_frames: int = 60
    width: int = 160
    height: int = 120
    fov_deg: float = 55.0
    radius: float = 4.5
    elevation_start_deg: float = 20.0
    elevation_end_deg: float = 35.0
    arc_deg: float = 300.0  # a handheld-like sweep, not a closed loop
    dynamic: bool = True
    supersample: int = 2
    fps: int = 15

    def validate(self) -> None:
        if self.num_frames < 2:
            raise InputError(f"a synthetic video needs at least 2 frames, got {self.num_frames}")
        if self.width < 16 or self.height < 16 or self.width % 2 or self.height % 2:
            raise InputError(f"frame size must be even and at least 16x16 (mp4 needs even sizes), got "
                             f"{self.width}x{self.height}")
        if not 5.0 < self.fov_deg < 170.0:
            raise InputError(f"field of view must be between 5 and 170 degrees, got {self.fov_deg}")


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    seed: int


STATIC_SPHERES = (Sphere((0.0, 0.0, 0.7), 0.7, 1), Sphere((1.3, -0.7, 0.45), 0.45, 2), Sphere((-1.1, 1.0, 0.35), 0.35, 3))


def moving_sphere(time: float) -> Sphere:
    """The dynamic variant's sphere: half a circle around the centre while bouncing once."""
    angle = math.pi * time
    return Sphere((1.5 * math.cos(angle), 1.5 * math.sin(angle), 0.35 + 0.5 * math.sin(math.pi * time)), 0.3, 4)


def _hash(ix: Tensor, iy: Tensor, seed: float) -> Tensor:
    """A value in [0, 1) per integer cell: the classic fract(sin(dot) * 43758.5453) hash."""
    return torch.frac(torch.sin(ix * 12.9898 + iy * 78.233 + seed * 37.719) * 43758.5453).abs()


def texture(u: Tensor, v: Tensor, seed: int) -> Tensor:
    """Albedo ``[..., 3]`` at surface coordinates ``u, v [...]``: random colours on cells at two scales,
    corner-rich so SIFT finds features, smooth nowhere so the video has parallax cues everywhere."""
    colors = []
    for scale, weight in ((1.0, 0.6), (3.0, 0.4)):
        iu, iv = torch.floor(u * scale), torch.floor(v * scale)
        colors.append(weight * torch.stack([_hash(iu, iv, seed * 3 + c + scale) for c in range(3)], dim=-1))
    return 0.15 + 0.8 * sum(colors)


def _shade(albedo: Tensor, normal: Tensor) -> Tensor:
    light = torch.nn.functional.normalize(normal.new_tensor(LIGHT), dim=0)
    return albedo * (0.35 + 0.65 * (normal @ light).clamp(min=0))[..., None]


def _intersect_sphere(rays: RayBundle, sphere: Sphere) -> Tensor:
    """Ray parameter ``[...]`` of the nearest hit in front of the origin, ``inf`` for a miss."""
    center = rays.origins.new_tensor(sphere.center)
    oc = rays.origins - center
    a = (rays.directions * rays.directions).sum(-1)
    b = 2 * (oc * rays.directions).sum(-1)
    c = (oc * oc).sum(-1) - sphere.radius**2
    disc = b * b - 4 * a * c
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
    return torch.where((disc >= 0) & (t > 1e-6), t, torch.full_like(t, math.inf))


def trace(rays: RayBundle, spheres: tuple[Sphere, ...]) -> tuple[Tensor, Tensor]:
    """Colour ``[..., 3]`` in [0, 1] and ray parameter of the first hit ``[...]`` (``inf`` for sky)."""
    dz = rays.directions[..., 2]
    t_ground = torch.where(dz < -1e-9, -rays.origins[..., 2] / dz, torch.full_like(dz, math.inf))
    hit_ground = rays.origins + t_ground[..., None] * rays.directions
    inside = (hit_ground[..., 0].abs() < GROUND_HALF_SIZE) & (hit_ground[..., 1].abs() < GROUND_HALF_SIZE)
    t_ground = torch.where(inside, t_ground, torch.full_like(dz, math.inf))
    t_best = t_ground
    color = rays.origins.new_tensor(SKY).expand(*dz.shape, 3).clone()
    ground = torch.isfinite(t_ground)
    up = rays.origins.new_tensor([0.0, 0.0, 1.0]).expand(*dz.shape, 3)
    color[ground] = _shade(texture(hit_ground[..., 0] * 2, hit_ground[..., 1] * 2, 0), up)[ground]
    for sphere in spheres:
        t = _intersect_sphere(rays, sphere)
        closer = t < t_best
        if not closer.any():
            continue
        t_best = torch.where(closer, t, t_best)
        hit = rays.origins[closer] + t[closer][:, None] * rays.directions[closer]
        normal = (hit - hit.new_tensor(sphere.center)) / sphere.radius
        azimuth = torch.atan2(normal[:, 1], normal[:, 0])
        polar = torch.acos(normal[:, 2].clamp(-1, 1))
        cells = 3.0 * sphere.radius / 0.5  # about the ground's cell size, whatever the radius
        albedo = texture(azimuth / math.pi * cells, polar / math.pi * cells, sphere.seed)
        color[closer] = _shade(albedo, normal)
    return color.clamp(0, 1), t_best


def moving_object_mask(rays: RayBundle, time: float) -> Tensor:
    """Bool ``[...]``: where the moving sphere is what a ray sees first (its visible silhouette at ``time``)."""
    sphere = moving_sphere(time)
    _, t_first = trace(rays, STATIC_SPHERES + (sphere,))
    t_sphere = _intersect_sphere(rays, sphere)
    return torch.isfinite(t_sphere) & (t_sphere <= t_first)


@dataclass(frozen=True)
class SyntheticVideo:
    frames: np.ndarray  # [N, H, W, 3] uint8
    depth: np.ndarray  # [N, H, W] float32 z-depth at pixel centres, inf for sky
    cameras: Cameras  # OpenCV, float64
    times: np.ndarray  # [N] in [0, 1]
    config: SyntheticConfig
    masks: np.ndarray | None = None  # [N, H, W] bool, the moving object's visible silhouette (dynamic only)
    static: np.ndarray | None = None  # [N, H, W, 3] uint8, every frame without the moving object (dynamic only)


def video_cameras(config: SyntheticConfig) -> Cameras:
    """The moving camera: an arc of ``arc_deg`` around the scene, rising in elevation, looking at its centre."""
    spec = OrbitSpec(center=torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64), radius=config.radius,
                     up=torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), elevation_deg=config.elevation_start_deg)
    # spiral() spaces frames over [0, 1) of `turns`; scale so the last frame lands at the arc's end.
    turns = config.arc_deg / 360.0 * config.num_frames / (config.num_frames - 1)
    c2w = spiral(spec, config.num_frames, config.elevation_start_deg, config.elevation_end_deg, turns=turns)
    focal = 0.5 * config.width / math.tan(math.radians(config.fov_deg) / 2)
    return Cameras.from_params(focal, focal, config.width / 2, config.height / 2, config.width, config.height, c2w)


def render_synthetic_video(config: SyntheticConfig, show_progress: bool = True) -> SyntheticVideo:
    config.validate()
    cameras = video_cameras(config)
    times = np.linspace(0.0, 1.0, config.num_frames)
    fine = cameras.scaled(config.supersample)
    frames, depths, masks, static = [], [], [], []

    def frame(i: int, spheres: tuple[Sphere, ...]) -> np.ndarray:
        color, _ = trace(image_rays(fine, i, near=1e-3, far=1e3), spheres)
        s = config.supersample  # box-filter the supersampled image down: anti-aliased edges
        color = color.reshape(config.height, s, config.width, s, 3).mean(dim=(1, 3))
        return (color.numpy() * 255 + 0.5).astype(np.uint8)

    for i in progress(range(config.num_frames), "render synthetic video", enabled=show_progress):
        spheres = STATIC_SPHERES + ((moving_sphere(float(times[i])),) if config.dynamic else ())
        frames.append(frame(i, spheres))
        rays = image_rays(cameras, i, near=1e-3, far=1e3)
        _, depth = trace(rays, spheres)
        depths.append(depth.float().numpy())
        if config.dynamic:  # ground truth of a static/dynamic decomposition
            masks.append(moving_object_mask(rays, float(times[i])).numpy())
            static.append(frame(i, STATIC_SPHERES))
    return SyntheticVideo(np.stack(frames), np.stack(depths), cameras, times, config,
                          np.stack(masks) if masks else None, np.stack(static) if static else None)


def transforms_payload(cameras: Cameras, file_paths: list[str], times) -> dict:
    """A nerfstudio ``transforms.json`` (one shared pinhole camera; c2w in OpenGL axes) for ``cameras``."""
    K = cameras.K[0]
    c2w_gl = opencv_to_opengl_c2w(cameras.c2w.double())
    return {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "w": int(cameras.width[0]), "h": int(cameras.height[0]),
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "aabb": [list(SCENE_AABB[0]), list(SCENE_AABB[1])],
        "frames": [
            {"file_path": path, "transform_matrix": c2w_gl[i].tolist(), "time": float(times[i]), "frame_index": i}
            for i, path in enumerate(file_paths)
        ],
    }


def write_synthetic_video(video: SyntheticVideo, out: Path, overwrite: bool = False) -> Path:
    """Write ``video.mp4``, ``images/``, ``depth.npy``, ``transforms.json`` (ground truth), ``config.json`` and,
    for the dynamic variant, ``masks/`` of the moving object and ``static/``, every frame without it (named as
    ``images/``)."""
    import imageio.v3 as iio

    with staged_output(out, "synth", overwrite) as tmp:
        (tmp / "images").mkdir()
        paths = []
        for i, frame in enumerate(video.frames):
            paths.append(f"images/frame_{i:05d}.png")
            iio.imwrite(tmp / paths[-1], frame)
        iio.imwrite(tmp / "video.mp4", video.frames, fps=video.config.fps, codec="libx264", quality=9,
                    macro_block_size=1)
        np.save(tmp / "depth.npy", video.depth)
        if video.masks is not None:  # what `vidnerf ingest --masks` reads: non-zero = moving object
            (tmp / "masks").mkdir()
            for i, mask in enumerate(video.masks):
                iio.imwrite(tmp / "masks" / f"{i:05d}.png", mask.astype(np.uint8) * 255)
        if video.static is not None:
            (tmp / "static").mkdir()
            for path, frame in zip(paths, video.static):
                iio.imwrite(tmp / "static" / Path(path).name, frame)
        atomic_write_json(tmp / "transforms.json", transforms_payload(video.cameras, paths, video.times))
        atomic_write_json(tmp / "config.json", asdict(video.config))
    return Path(out) / "video.mp4"


def make_synthetic_dataset(config: SyntheticConfig, out: Path, overwrite: bool = False,
                           show_progress: bool = True) -> Path:
    """Check ``out`` first (fail before the work, not after), render, write; returns the video's path."""
    config.validate()
    check_output(out, overwrite)
    return write_synthetic_video(render_synthetic_video(config, show_progress), out, overwrite)


def static_surface_distance(points: Tensor) -> Tensor:
    """Distance ``[N]`` of world ``points [N, 3]`` to the nearest static surface of the synthetic scene (the ground
    square and the static spheres, known analytically): what an exported mesh of its static layer is scored by."""
    p = points.double()
    outside = (p[:, :2].abs() - GROUND_HALF_SIZE).clamp(min=0)  # beyond the square's edge, in x and y
    distance = torch.sqrt(p[:, 2] ** 2 + (outside ** 2).sum(-1))
    for sphere in STATIC_SPHERES:
        distance = torch.minimum(distance, ((p - p.new_tensor(sphere.center)).norm(dim=-1) - sphere.radius).abs())
    return distance


def visible_static_points(video: SyntheticVideo, every: int = 1) -> Tensor:
    """World points ``[M, 3]`` of the static surfaces the video's frames see (every ``every``-th frame's pixels,
    the moving object's left out), from the exact depth: the reference an exported mesh must cover."""
    points = []
    for i in range(0, len(video.frames), every):
        rays = image_rays(video.cameras, i, near=1e-3, far=1e3)
        depth = torch.from_numpy(video.depth[i]).double()
        keep = torch.isfinite(depth)
        if video.masks is not None:
            keep &= ~torch.from_numpy(video.masks[i])
        points.append(rays.origins[keep].double() + depth[keep][:, None] * rays.directions[keep].double())
    return torch.cat(points)
