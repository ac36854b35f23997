"""``vidnerf export RUN --out DIR``: a trained run as 3D files for MeshLab, Blender or open3d.

- ``mesh``: the static scene as a coloured triangle mesh, by TSDF fusion (open3d's ``VoxelBlockGrid``) of the
  depth and colour the run renders from its training cameras (``--method tsdf``), or by marching cubes of its
  density on a grid (``--method density``, open3d's ``create_isosurfaces``, coloured by the field);
- ``points``: a coloured point cloud, pixels whose opacity exceeds 1/2 back-projected to the depth where their
  opacity reaches 1/2 (``--depth median``; or their expected depth), statistical outliers removed, normals
  estimated (as nerfstudio's ``ns-export pointcloud``);
- ``dynamic``: for a dynamic run, one point cloud per time (``dynamic_t{k:03d}.ply``) of what moves: the
  dynamic layer of a decomposition, the full scene of another dynamic model;
- ``cameras``: the training cameras as a line set of frustums.

For a decomposition (and for fastdyn, its space-only render) the mesh and the points are of the static layer:
the scene with what moves removed. Everything is in the dataset's world frame, or with ``colmap_frame`` mapped
back through the ingest's ``normalization.matrix`` onto COLMAP's ``sparse/0``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, image_rays
from geometry.errors import require_choice
from models.layers import layer_renderer, layers_of
from models.rendering import RenderOutput
from pipeline.io import atomic_write_json, write_ply
from pipeline.loaded_run import DEFAULT_CHUNK, LoadedRun, render_view, run_for_rendering
from pipeline.outputs import check_output, check_output_path, staged_output
from pipeline.progress import progress

WHAT = ("mesh", "points", "dynamic", "cameras")
METHODS = ("tsdf", "density")
DEPTHS = ("median", "expected")


@dataclass(frozen=True)
class ExportConfig:
    what: tuple[str, ...] = ("mesh", "points", "cameras")
    method: str = "tsdf"  # the mesh: TSDF fusion of rendered depth, or marching cubes of the density
    every: int = 1  # every k-th training camera renders for the mesh and the points
    scale: float = 1.0  # render resolution relative to the training images
    voxels: int = 256  # TSDF voxels (or density samples) along the scene box's longest side
    opacity_threshold: float = 0.5  # a pixel is a surface point where its opacity exceeds this
    # a pixel's depth: where its opacity reaches 1/2 (median; the expected depth where a renderer has no median)
    # or the expected depth sum_i w_i t_i / opacity, which a faint layer in front of a surface pulls forward
    depth: str = "median"
    times: int = 8  # dynamic: point clouds at this many times spread over [0, 1]
    max_points: int = 1_000_000  # the point cloud is randomly thinned to at most this many points
    colmap_frame: bool = False  # map everything back to COLMAP's frame (sparse/0) through normalization.matrix
    seed: int = 0

    def validate(self) -> None:
        for item in self.what:
            require_choice("--what", item, WHAT)
        require_choice("--method", self.method, METHODS)
        require_choice("--depth", self.depth, DEPTHS)
        if not self.what:
            raise InputError(f"--what needs at least one of: {', '.join(WHAT)}")
        if self.every < 1 or self.times < 1 or self.max_points < 1:
            raise InputError("--every, --times and --max-points must be at least 1")
        if not 16 <= self.voxels <= 2048:
            raise InputError(f"--voxels must lie between 16 and 2048, got {self.voxels}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise InputError(f"--scale must be positive, got {self.scale}")
        if not 0 < self.opacity_threshold < 1:
            raise InputError(f"--opacity-threshold must lie strictly between 0 and 1, got {self.opacity_threshold}")


# ----------------------------------------------------------------------------------------------- geometry


def surface_depth(result: RenderOutput, threshold: float, kind: str = "median") -> tuple[Tensor, Tensor]:
    """The z-depth ``[H, W]`` of a rendered view's surface pixels (0 elsewhere) and their mask ``[H, W]``: the
    pixels whose opacity exceeds ``threshold``, at the depth where their opacity reaches 1/2 (``median``, from
    renderers that give it; a pixel that never reaches 1/2 is left out) or at the expected depth ``D /
    opacity`` (``expected``, and ``median`` from a renderer without one)."""
    opacity = result.opacity[..., 0]
    keep = opacity > threshold
    if kind == "median" and result.median_depth is not None:
        z = result.median_depth[..., 0]
        keep = keep & (z > 0)
    else:
        z = result.depth[..., 0] / opacity.clamp(min=1e-6)
    return torch.where(keep, z, torch.zeros_like(z)), keep


def backproject(depth: Tensor, keep: Tensor, cameras: Cameras, index: int) -> Tensor:
    """World points ``[M, 3]`` of the ``keep [H, W]`` pixels of camera ``index`` at z-depths ``depth [H, W]``
    along their rays (rays have camera-z 1, so a ray parameter is a z-depth)."""
    rays = image_rays(cameras, index, 0.0, 1.0)
    return rays.origins[keep] + depth[keep][:, None] * rays.directions[keep]


def tsdf_mesh(frames, voxel_size: float, depth_max: float, trunc_voxels: float = 4.0, show_progress: bool = False):
    """A coloured legacy ``open3d.geometry.TriangleMesh`` fused from ``frames``: ``(depth [H, W] z-depth, 0
    where unknown; rgb [H, W, 3] in [0, 1]; K [3, 3]; c2w [4, 4] OpenCV)`` by open3d's tensor ``VoxelBlockGrid``
    (the legacy ScalableTSDFVolume returned empty meshes with open3d-cpu 0.20)."""
    import open3d as o3d

    device = o3d.core.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                         attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
                                         attr_channels=((1), (1), (3)), voxel_size=voxel_size,
                                         block_resolution=8, block_count=100_000, device=device)
    for depth, rgb, K, c2w in progress(frames, "tsdf fusion", enabled=show_progress):
        depth_image = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth, np.float32)))
        color_image = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb, np.float32)))
        intrinsic = o3d.core.Tensor(np.asarray(K, np.float64))
        extrinsic = o3d.core.Tensor(np.linalg.inv(np.asarray(c2w, np.float64)))
        blocks = grid.compute_unique_block_coordinates(depth_image, intrinsic, extrinsic, 1.0, depth_max,
                                                       trunc_voxels)
        grid.integrate(blocks, depth_image, color_image, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels)
    return grid.extract_triangle_mesh().to_legacy()


def density_mesh(density_fn, color_fn, aabb: Tensor, voxels: int, iso: float, chunk: int = 1 << 18):
    """Marching cubes (open3d's ``create_isosurfaces``, flying edges) of ``density_fn(points [N, 3]) -> [N]`` on
    a grid of ``voxels`` samples along the box's longest side, at the level ``iso``; vertices coloured by
    ``color_fn(points, normals) -> [N, 3]`` (None: no colour). A legacy ``TriangleMesh`` in world space."""
    import open3d as o3d

    lo, hi = aabb[0].double(), aabb[1].double()
    spacing = float((hi - lo).max()) / (voxels - 1)
    counts = [int(math.floor(float(hi[a] - lo[a]) / spacing)) + 1 for a in range(3)]
    axes = [lo[a] + spacing * torch.arange(counts[a], dtype=torch.float64) for a in range(3)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3).float()
    with torch.no_grad():
        values = torch.cat([density_fn(points[i:i + chunk]).float() for i in range(0, len(points), chunk)])
    volume = values.reshape(*counts).permute(2, 1, 0).contiguous()  # [z, y, x]: the voxel at [z, y, x] is (x, y, z)
    mesh = o3d.t.geometry.TriangleMesh.create_isosurfaces(o3d.core.Tensor(volume.numpy()), [float(iso)])
    legacy = mesh.to_legacy()
    if len(legacy.vertices) == 0:
        return legacy
    vertices = torch.from_numpy(np.asarray(legacy.vertices)).double() * spacing + lo
    legacy.vertices = o3d.utility.Vector3dVector(vertices.numpy())
    legacy.compute_vertex_normals()
    if color_fn is not None:
        normals = torch.from_numpy(np.asarray(legacy.vertex_normals)).float()
        with torch.no_grad():
            colors = torch.cat([color_fn(vertices[i:i + chunk].float(), normals[i:i + chunk])
                                for i in range(0, len(vertices), chunk)])
        legacy.vertex_colors = o3d.utility.Vector3dVector(colors.clamp(0, 1).double().numpy())
    return legacy


def point_cloud(points: Tensor, colors: Tensor, max_points: int, seed: int, neighbours: int = 20,
                std_ratio: float = 2.0):
    """A legacy ``PointCloud`` of at most ``max_points`` of ``points [M, 3]`` / ``colors [M, 3]``, statistical
    outliers (mean distance to ``neighbours`` beyond ``std_ratio`` standard deviations) removed, normals
    estimated; returns it and the number of outliers removed."""
    import open3d as o3d

    if len(points) > max_points:
        keep = torch.randperm(len(points), generator=torch.Generator().manual_seed(seed))[:max_points]
        points, colors = points[keep], colors[keep]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.double().numpy()))
    cloud.colors = o3d.utility.Vector3dVector(colors.clamp(0, 1).double().numpy())
    removed = 0
    if len(points) > neighbours:
        cloud, kept = cloud.remove_statistical_outlier(neighbours, std_ratio)
        removed = len(points) - len(kept)
    if len(cloud.points) >= 3:
        cloud.estimate_normals()
    return cloud, removed


def camera_lines(cameras: Cameras, scale: float):
    """A legacy ``LineSet`` of every camera's frustum (``scale``: its depth in world units)."""
    import open3d as o3d

    lines = o3d.geometry.LineSet()
    for i in range(len(cameras)):
        K = cameras.K[i].double().numpy()
        w2c = np.linalg.inv(cameras.c2w[i].double().numpy())
        lines += o3d.geometry.LineSet.create_camera_visualization(int(cameras.width[i]), int(cameras.height[i]),
                                                                  K, w2c, scale)
    return lines


def write_cloud(path: Path, cloud) -> None:
    """A point cloud as PLY; an empty one too (open3d refuses to write those, a reader still wants the file)."""
    import open3d as o3d

    if len(cloud.points) == 0:
        write_ply(path, np.zeros((0, 3)), np.zeros((0, 3)))
    elif not o3d.io.write_point_cloud(str(path), cloud):
        raise OSError(f"open3d could not write {path}")


def quiet_open3d() -> None:
    """Only open3d's errors on the terminal (not its colour-clamping and progress chatter)."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


# ------------------------------------------------------------------------------------------------ the run


def export(run: Path, out: Path, config: ExportConfig, overwrite: bool = False, device: str = "auto",
           chunk: int = DEFAULT_CHUNK, show_progress: bool = True) -> dict:
    """Write the asked-for files and ``export.json`` into ``out`` (built beside it, swapped in when complete)."""
    config.validate()
    check_output(out, overwrite, inputs=(run,))
    with run_for_rendering(run, "export", device, chunk) as loaded:
        check_output_path(out, overwrite, inputs=(run, loaded.dataset.root))
        spec = loaded.config.model_config.spec
        if "dynamic" in config.what and not spec.dynamic:
            raise InputError(f"--what dynamic needs a dynamic run; {run} is {loaded.config.model}, a static model")
        back = _to_colmap(loaded) if config.colmap_frame else None
        with staged_output(out, "export", overwrite) as tmp:
            return _export_into(tmp, Path(out), Path(run), loaded, config, back, chunk, show_progress)


def _to_colmap(loaded: LoadedRun) -> np.ndarray:
    """The 4x4 inverse of the ingest's normalisation (dataset world -> COLMAP's)."""
    root = loaded.dataset.root
    meta = root / "transforms.json" if root.is_dir() else None
    normalization = json.loads(meta.read_text()).get("normalization") if meta and meta.is_file() else None
    if not normalization or "matrix" not in normalization:
        raise InputError(f"--colmap-frame needs a dataset made by vidnerf ingest (transforms.json with "
                         f"'normalization'); {root} has none")
    return np.linalg.inv(np.asarray(normalization["matrix"], dtype=np.float64))


def _surface_renderer(loaded: LoadedRun, depth: str) -> tuple[str, torch.nn.Module]:
    """The layer the mesh and the points are made of: the static layer where the model has one."""
    layer = "static" if "static" in layers_of(loaded.model) else "full"
    return layer, _layer_for_depth(loaded, layer, depth)


def _layer_for_depth(loaded: LoadedRun, layer: str, depth: str) -> torch.nn.Module:
    """The renderer of ``layer``, rendering the depth where each pixel's opacity reaches 1/2 too when ``depth`` is
    ``median`` and it can (an occupancy renderer, ``RenderOutput.median_depth``; :func:`surface_depth` falls back
    to the expected depth elsewhere)."""
    renderer = layer_renderer(loaded.model, layer)
    if depth == "median" and hasattr(renderer, "render_median_depth"):
        renderer.render_median_depth = True
    return renderer


def _renders(loaded: LoadedRun, renderer, cameras: Cameras, indices: list[int], times, chunk: int, label: str,
             show_progress: bool):
    """Yield ``(index, RenderOutput)`` of each camera."""
    model = replace(loaded, model=renderer)
    for i in progress(indices, label, enabled=show_progress):
        yield i, render_view(model, cameras, i, None if times is None else float(times[i]), chunk)


def _export_into(tmp: Path, out: Path, run: Path, loaded: LoadedRun, config: ExportConfig, back, chunk: int,
                 show_progress: bool) -> dict:
    import open3d as o3d

    quiet_open3d()
    start = time.perf_counter()
    train = loaded.dataset.split("train")
    cameras = train.cameras.scaled(config.scale) if config.scale != 1 else train.cameras
    indices = list(range(0, len(cameras), config.every))
    aabb = loaded.dataset.aabb
    extent = float((aabb[1] - aabb[0]).max())
    layer, renderer = _surface_renderer(loaded, config.depth)
    summary = {"run": str(run), "out": str(out), "config": {**asdict(config), "what": list(config.what)},
               "layer": layer, "frame": "colmap" if back is not None else "dataset", "files": {}, "seconds": {}}
    finish = (lambda g: g.transform(back)) if back is not None else (lambda g: g)  # noqa: E731  in place, returned

    if "mesh" in config.what or "points" in config.what:
        t0 = time.perf_counter()
        points, colors, frames = [], [], []
        if "points" in config.what or config.method == "tsdf":
            for i, result in _renders(loaded, renderer, cameras, indices, train.times, chunk, f"render {layer}",
                                      show_progress):
                depth, keep = surface_depth(result, config.opacity_threshold, config.depth)
                points.append(backproject(depth, keep, cameras, i))
                colors.append(result.rgb[keep])
                frames.append((depth.numpy(), result.rgb.clamp(0, 1).numpy(), cameras.K[i].numpy(),
                               cameras.c2w[i].numpy()))
        summary["seconds"]["render"] = round(time.perf_counter() - t0, 2)
        if "mesh" in config.what:
            t0 = time.perf_counter()
            mesh = _mesh(loaded, renderer, config, frames, aabb, extent, show_progress)
            if len(mesh.vertices) == 0:
                other = "density" if config.method == "tsdf" else "tsdf"
                raise InputError(f"the {layer} layer gave an empty mesh (nothing above the opacity or density "
                                 f"threshold); train longer or try --method {other}")
            o3d.io.write_triangle_mesh(str(tmp / "mesh.ply"), finish(mesh))
            summary["files"]["mesh"] = {"file": "mesh.ply", "vertices": len(mesh.vertices),
                                        "triangles": len(mesh.triangles), "method": config.method}
            summary["seconds"]["mesh"] = round(time.perf_counter() - t0, 2)
        if "points" in config.what:
            t0 = time.perf_counter()
            cloud, removed = point_cloud(torch.cat(points), torch.cat(colors), config.max_points, config.seed)
            write_cloud(tmp / "points.ply", finish(cloud))
            summary["files"]["points"] = {"file": "points.ply", "points": len(cloud.points),
                                          "outliers_removed": removed}
            summary["seconds"]["points"] = round(time.perf_counter() - t0, 2)
    if "dynamic" in config.what:
        t0 = time.perf_counter()
        summary["files"]["dynamic"] = _dynamic_clouds(tmp, loaded, cameras, config, chunk, finish, show_progress)
        summary["seconds"]["dynamic"] = round(time.perf_counter() - t0, 2)
    if "cameras" in config.what:
        o3d.io.write_line_set(str(tmp / "cameras.ply"), finish(camera_lines(train.cameras, 0.05 * extent)))
        summary["files"]["cameras"] = {"file": "cameras.ply", "cameras": len(train.cameras)}
    summary["seconds"]["total"] = round(time.perf_counter() - start, 2)
    atomic_write_json(tmp / "export.json", summary)
    return summary


def _mesh(loaded: LoadedRun, renderer, config: ExportConfig, frames, aabb: Tensor, extent: float,
          show_progress: bool):
    voxel = extent / config.voxels
    if config.method == "tsdf":
        return tsdf_mesh(frames, voxel, depth_max=float(loaded.dataset.far), show_progress=show_progress)
    field = renderer.field if hasattr(renderer, "field") else None
    if field is None:
        raise InputError(f"--method density needs an occupancy model (fast, fastdyn, fastdef, decomp); "
                         f"{loaded.config.model} has no single field; use --method tsdf")
    time0 = lambda p: p.new_zeros(p.shape[0], 1)  # noqa: E731  static fields ignore it; a dynamic one is at t = 0
    iso = math.log(2.0) / voxel  # half the light stopped within one voxel
    return density_mesh(lambda p: field.density(p, time0(p)),
                        lambda p, n: field(p, -torch.nn.functional.normalize(n, dim=-1), time0(p)).rgb,
                        aabb, config.voxels, iso)


def _dynamic_clouds(tmp: Path, loaded: LoadedRun, cameras: Cameras, config: ExportConfig, chunk: int, finish,
                    show_progress: bool) -> dict:
    """``dynamic_t{k:03d}.ply``: at each of ``config.times`` times, the pixels of what moves (the dynamic layer,
    or the full scene for a model without one) from a spread of training cameras, back-projected."""
    layer = "dynamic" if "dynamic" in layers_of(loaded.model) else "full"
    renderer = _layer_for_depth(loaded, layer, config.depth)
    views = sorted(set(np.linspace(0, len(cameras) - 1, min(8, len(cameras))).round().astype(int).tolist()))
    times = [k / max(1, config.times - 1) for k in range(config.times)]
    files, counts = [], []
    model = replace(loaded, model=renderer)
    for k in progress(range(config.times), f"{layer} points over time", enabled=show_progress):
        points, colors = [], []
        for i in views:
            result = render_view(model, cameras, i, times[k], chunk)
            depth, keep = surface_depth(result, config.opacity_threshold, config.depth)
            points.append(backproject(depth, keep, cameras, i))
            colors.append(result.rgb[keep])
        cloud, _ = point_cloud(torch.cat(points), torch.cat(colors), config.max_points, config.seed)
        name = f"dynamic_t{k:03d}.ply"
        write_cloud(tmp / name, finish(cloud))
        files.append(name)
        counts.append(len(cloud.points))
    return {"files": files, "times": times, "points": counts, "layer": layer, "cameras": views}


def surface_chamfer(mesh, truth_points: Tensor, distance_to_truth, samples: int = 200_000, seed: int = 0) -> dict:
    """Chamfer distance between a legacy mesh and a true surface: the mean of (a) the distance from ``samples``
    points spread uniformly over the mesh to the truth (``distance_to_truth(points [N, 3]) -> [N]``, analytic) and
    (b) the distance from each of ``truth_points [M, 3]`` (the visible true surface) to the nearest mesh sample;
    both halves and their 95th percentiles too."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    cloud = mesh.sample_points_uniformly(samples)
    on_mesh = torch.from_numpy(np.asarray(cloud.points))
    accuracy = distance_to_truth(on_mesh).double()
    truth = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(truth_points.double().numpy()))
    completeness = torch.from_numpy(np.asarray(truth.compute_point_cloud_distance(cloud)))
    return {"chamfer": 0.5 * float(accuracy.mean() + completeness.mean()), "accuracy": float(accuracy.mean()),
            "completeness": float(completeness.mean()), "accuracy_p95": float(accuracy.quantile(0.95)),
            "completeness_p95": float(completeness.quantile(0.95)), "mesh_samples": samples,
            "truth_points": len(truth_points)}
