"""``vidnerf eval``: render a trained run's split, score it, keep the images; the run loading and view rendering
that ``vidnerf render-orbit`` (:mod:`pipeline.render`) shares.

Images are rendered in chunks of rays (bounded memory at any resolution) without gradients. Depth maps are
``D = sum_i w_i t_i`` (camera z-depth), shown with the turbo colour map between the dataset's near and far.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, image_rays
from models import fused
from models.layers import layer_renderer, layers_of
from models.registry import build_model
from models.rendering import RenderOutput, render_chunked
from pipeline.data.datasets import Dataset
from pipeline.data.images import encode_rgb
from pipeline.data.references import LayerReferences
from pipeline.distributed import Rendezvous, process_group
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.metrics import iou_and_f1, mask_scores, mse, mse_to_psnr, pooled_psnr
from pipeline.outputs import locked, staged_output
from pipeline.progress import progress
from pipeline.run import load_checkpoint, load_weights
from pipeline.train_config import TrainConfig, read_run_config, resolve_device, run_dataset

DEFAULT_CHUNK = 8192
DEFAULT_MASK_THRESHOLD = 0.5  # a pixel is dynamic where the decomposition's mask exceeds this


@dataclass
class LoadedRun:
    config: TrainConfig
    dataset: Dataset
    model: torch.nn.Module
    device: torch.device
    step: int
    # set: the first and last training time, which every render holds its time to (held_time, eval
    # --hold-times); None: times rendered as asked (the field's own extrapolation beyond its training frames)
    time_range: tuple[float, float] | None = None


def trained_time_range(dataset: Dataset) -> tuple[float, float] | None:
    """The first and last time of ``dataset``'s training frames; None for static data."""
    times = dataset.split("train").times
    return None if times is None else (float(times.min()), float(times.max()))


def held_time(time_value: float | None, time_range: tuple[float, float] | None) -> float | None:
    """``time_value`` held to ``time_range``: a time before the first training frame or after the last is
    rendered as the nearest trained time, the scene as last seen, instead of what the field's time cells (an end
    cell of K-Planes' time planes that one frame barely touched, an MLP's extrapolation) make of it. Neither is
    better on the full render in bench/held_times.py's probe, so eval uses it only with ``--hold-times``. None
    (static) stays None, as does every time when ``time_range`` is None."""
    if time_value is None or time_range is None:
        return time_value
    return min(max(time_value, time_range[0]), time_range[1])


def load_run(run: Path, device: str = "auto") -> LoadedRun:
    dev = resolve_device(device)
    config = read_run_config(run)
    if not (Path(run) / "checkpoint.pt").exists():
        load_checkpoint(Path(run), dev)  # its one-line error, before the dataset is read
    dataset = run_dataset(config)
    state = load_checkpoint(Path(run), dev)
    return _loaded(config, dataset, state["model"], int(state["step"]), dev, Path(run))


def _loaded(config: TrainConfig, dataset: Dataset, weights: dict, step: int, device: torch.device, run: Path
            ) -> LoadedRun:
    if device.type == "cpu":
        fused.flush_denormals()
    model = build_model(config.model_config, dataset.aabb).to(device)
    load_weights(model, weights, run)
    model.eval()
    return LoadedRun(config, dataset, model, device, step)


def shared_run(loaded: LoadedRun) -> dict:
    """What the other ranks of a rendering command need of rank 0's loaded run (:func:`run_from_shared`)."""
    return {"config": loaded.config, "step": loaded.step,
            "weights": {k: v.cpu() for k, v in loaded.model.state_dict().items()}}


def run_from_shared(shared: dict, device: str) -> LoadedRun:
    """A rank other than 0: rank 0's run (its settings and weights) over this machine's copy of the dataset."""
    config = shared["config"]
    dataset = run_dataset(config)
    dev = resolve_device(device)
    weights = {k: v.to(dev) for k, v in shared["weights"].items()}
    return _loaded(config, dataset, weights, shared["step"], dev, Path("<process 0's run>"))


def render_view(loaded: LoadedRun, cameras: Cameras, index: int, time_value: float | None = None,
                chunk: int = DEFAULT_CHUNK) -> RenderOutput:
    """One view at ``time_value`` (held to ``loaded.time_range`` where that is set, :func:`held_time`)."""
    ds, time_value = loaded.dataset, held_time(time_value, loaded.time_range)
    rays = image_rays(cameras, index, ds.near, ds.far, time_value).map(lambda t: t.to(loaded.device))
    out = render_chunked(loaded.model.for_image(time_value), rays, chunk, ds.background.to(loaded.device))
    return out.with_per_ray(out.rgb.cpu(), out.depth.cpu(), out.opacity.cpu(),
                            {k: v.cpu() for k, v in out.per_ray().items()})


def time_of(data, index: int) -> float | None:
    """The time of view ``index`` of a split (None for a static dataset), as :func:`render_view` takes it."""
    return None if data.times is None else float(data.times[index])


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


def ssim(prediction: Tensor, target: Tensor, padding: str = "same") -> float:
    """SSIM (11x11 Gaussian window, sigma 1.5) from kornia, on ``[H, W, 3]`` images in [0, 1]; ``padding``
    ``same`` (reflected borders) or ``valid`` (only windows inside the image: D-NeRF's and TiNeuVox's)."""
    from kornia.metrics import ssim as kornia_ssim

    to_bchw = lambda x: x.permute(2, 0, 1)[None].float()  # noqa: E731
    return float(kornia_ssim(to_bchw(prediction), to_bchw(target), window_size=11, padding=padding).mean())


# What each metric of metrics.json is (the published D-NeRF numbers are psnr_pooled and ssim_valid).
METRIC_PROTOCOL = {
    "psnr": "mean of per-image PSNRs", "psnr_pooled": "PSNR of the MSE pooled over all pixels of all images",
    "ssim": "mean SSIM, 11x11 Gaussian window, reflected ('same') borders",
    "ssim_valid": "mean SSIM, 11x11 Gaussian window (sigma 1.5), no padding ('valid')",
    "mask_iou": "IoU of the dynamic mask (> mask_threshold) with masks/, pixels pooled over the split",
    "mask_f1": "F1 of the dynamic mask (> mask_threshold) with masks/, pixels pooled over the split",
    "static_psnr": "mean per-image PSNR of the static layer against static/ (static_psnr_pooled: pooled MSE)",
}


def evaluated_layers(loaded: LoadedRun, references: LayerReferences) -> dict[str, torch.nn.Module]:
    """The layer renderers eval uses beyond the full render: every layer of a layered model (decomp); the
    space-only static layer of a fastdyn run only where the dataset has ``static/`` to score it against."""
    names = [n for n in layers_of(loaded.model) if n != "full"]
    if not loaded.config.model_config.spec.layered and "static" not in references.files:
        names = []
    return {name: layer_renderer(loaded.model, name) for name in names}


def _evaluate_layers(files: dict[str, bytes], loaded: LoadedRun, layers: dict, references: LayerReferences, data,
                     i: int, time_value: float | None, full: RenderOutput, chunk: int, mask_threshold: float) -> dict:
    """Render the other layers (and the mask) of view ``i`` into ``files``; their per-image scores."""
    ds, name = loaded.dataset, data.names[i]
    height, width = data.images.shape[1:3]
    entry = {}
    for layer, renderer in layers.items():
        result = render_view(replace(loaded, model=renderer), data.cameras, i, time_value, chunk)
        files[f"{name}_{layer}_rgb.png"] = encode_rgb(result.rgb)
        files[f"{name}_{layer}_depth.png"] = encode_rgb(colorize_depth(result.depth, ds.near, ds.far))
        truth = references.load(layer, name, width, height) if layer == "static" else None
        if truth is not None:
            error = mse(result.rgb, truth)
            entry.update(static_psnr=mse_to_psnr(error), static_mse=error, static_ssim=ssim(result.rgb, truth),
                         static_ssim_valid=ssim(result.rgb, truth, "valid"))
    if "mask" in full.layers:
        mask = full.layers["mask"]
        files[f"{name}_mask.png"] = encode_rgb(mask.clamp(0, 1).expand(*mask.shape[:-1], 3))
        truth = references.load("mask", name, width, height)
        if truth is not None:
            scores = mask_scores(mask[..., 0] > mask_threshold, truth)
            entry.update({f"mask_{key}": value for key, value in scores.items()})
    return entry


def layer_metrics(per_image: list[dict], references: LayerReferences, layers: set[str], mask_threshold: float
                  ) -> dict:
    """Split-level decomposition metrics: ``mask_iou`` and ``mask_f1`` pooled over every pixel of the split,
    ``static_psnr`` (mean of per-image, and pooled) and ``static_ssim``; a metric without its reference is
    None, with the reason under ``skipped``. ``layers``: those rendered besides the full one (a ``dynamic``
    layer comes with a mask)."""
    metrics, skipped = {"mask_threshold": mask_threshold}, {}
    if "dynamic" in layers:
        scored = [e for e in per_image if "mask_iou" in e]
        if scored:
            pooled = pooled_mask(scored)
            metrics.update(mask_iou=pooled["iou"], mask_f1=pooled["f1"],
                           mask_iou_mean=float(np.mean([e["mask_iou"] for e in scored])), mask_images=len(scored))
        else:
            metrics.update(mask_iou=None, mask_f1=None)
            skipped["mask"] = references.missing.get("mask", "no mask in masks/ matches an evaluated image")
    if "static" in layers:
        scored = [e for e in per_image if "static_psnr" in e]
        if scored:
            metrics.update(static_psnr=float(np.mean([e["static_psnr"] for e in scored])),
                           static_psnr_pooled=pooled_psnr([e["static_mse"] for e in scored]),
                           static_ssim=float(np.mean([e["static_ssim"] for e in scored])),
                           static_ssim_valid=float(np.mean([e["static_ssim_valid"] for e in scored])),
                           static_images=len(scored))
        else:
            metrics.update(static_psnr=None, static_ssim=None)
            skipped["static"] = references.missing.get("static", "no image in static/ matches an evaluated image")
    if skipped:
        metrics["skipped"] = skipped
    return metrics


def pooled_mask(entries: list[dict]) -> dict[str, float]:
    """IoU and F1 of the mask pixel counts (each entry's ``mask_*_pixels``, as eval records a view) summed over
    ``entries``: the split's pooled mask scores, or those of any group of its views."""
    return iou_and_f1(*(sum(e[f"mask_{k}_pixels"] for e in entries) for k in ("both", "true", "predicted")))


def with_render_steps(loaded: LoadedRun, steps_per_cell: float | None) -> None:
    """Make ``loaded``'s renders march ``steps_per_cell`` steps a grid cell (None: leave its run's setting);
    raises ``InputError`` for a model that marches no grid."""
    if steps_per_cell is None:
        return
    if not hasattr(loaded.model, "render_steps_per_cell"):
        raise InputError(f"--render-steps-per-cell is for the models that march an occupancy grid (fast, fastdyn, "
                         f"fastdef, decomp); this run's model is {loaded.config.model}")
    loaded.model.render_steps_per_cell = steps_per_cell


def require_run(run: Path) -> None:
    """Before a lock file is made in it: ``run`` must be a training run's folder."""
    if not (run / "config.json").is_file():
        raise InputError(f"{run} is not a training run (no config.json); train first (vidnerf train --out {run})")


@contextlib.contextmanager
def run_for_rendering(run: Path, command: str, device: str, chunk: int):
    """The checks every rendering command makes before any work (``--chunk``, ``--device``, a run folder), then
    the run loaded while its folder's lock is held for ``command``."""
    if chunk < 1:
        raise InputError(f"--chunk must be at least 1 ray, got {chunk}")
    resolve_device(device)
    require_run(Path(run))
    with locked(Path(run), command):
        yield load_run(run, device)


def on_every_rank(what: str, device: str, main: Callable[[Rendezvous], dict],
                  follow: Callable[[LoadedRun, Rendezvous], None]) -> dict:
    """A rendering command on every rank of torchrun's group; in one process just ``main``. Rank 0 runs
    ``main(rendezvous)``: it checks, locks and loads, calls ``rendezvous.start(shared_run(loaded))`` and renders its
    turns through ``rendezvous.in_turns``, writing every result. The other ranks receive rank 0's run and render
    their turns (``follow``), writing nothing; they return ``{}``, rank 0 its summary. Each rank takes its own
    command line's settings (torchrun gives them all the same)."""
    with process_group() as group:
        rendezvous = Rendezvous(group, what)
        if not rendezvous.is_main:
            follow(run_from_shared(rendezvous.wait_for_start(), device), rendezvous)
            return {}
        try:
            return main(rendezvous)
        except BaseException as error:
            rendezvous.abort(error)  # before start: the others stop with this reason
            raise


def evaluate(run: Path, split: str = "test", every: int = 1, device: str = "auto", chunk: int = DEFAULT_CHUNK,
             show_progress: bool = True, mask_threshold: float = DEFAULT_MASK_THRESHOLD,
             hold_times: bool = False, render_steps_per_cell: float | None = None) -> dict:
    """Render every ``every``-th image of ``split``; writes images and ``metrics.json`` to ``RUN/eval/<split>/``
    (built beside it and swapped in when complete: a failed evaluation keeps the previous one). A layered model
    also writes its static and dynamic layers and its mask, scored against the dataset's ``masks/`` and
    ``static/`` where it has them (``mask_threshold``: a pixel is dynamic where the mask exceeds it).
    ``hold_times``: a view at a time beyond the training frames' is rendered at the nearest trained time
    (:func:`held_time`; its entry says so as ``rendered_time``), not at its own. ``render_steps_per_cell``: an
    occupancy model's renders march that many steps a grid cell instead of its run's setting.

    Under torchrun the ranks take turns at the images and rank 0 writes them all (:func:`on_every_rank`): the
    same files as one process."""
    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    if not 0 < mask_threshold < 1:
        raise InputError(f"--mask-threshold must lie strictly between 0 and 1, got {mask_threshold}")
    if render_steps_per_cell is not None and not render_steps_per_cell > 0:
        raise InputError(f"--render-steps-per-cell must be positive, got {render_steps_per_cell:g}")

    def timed(loaded: LoadedRun) -> LoadedRun:
        with_render_steps(loaded, render_steps_per_cell)
        return replace(loaded, time_range=trained_time_range(loaded.dataset)) if hold_times else loaded

    def main(rendezvous: Rendezvous) -> dict:
        with run_for_rendering(run, "eval", device, chunk) as loaded:
            loaded = timed(loaded)
            loaded.dataset.split(split)  # an unknown split: its error before any output
            with staged_output(Path(run) / "eval" / split, "eval", overwrite=True) as out:
                rendezvous.start(shared_run(loaded))
                plan = EvalPlan.of(loaded, split, every)
                views = _views(loaded, plan, chunk, mask_threshold, rendezvous, show_progress)
                return _write_evaluation(out, loaded, plan, views, mask_threshold)

    def follow(loaded: LoadedRun, rendezvous: Rendezvous) -> None:
        loaded = timed(loaded)
        for _ in _views(loaded, EvalPlan.of(loaded, split, every), chunk, mask_threshold, rendezvous, False):
            pass

    return on_every_rank("evaluation", device, main, follow)


@dataclass
class EvalPlan:
    """What an evaluation renders: the split's images ``indices``, the layers beside the full render and the
    references they are scored against; built the same on every rank."""
    split: str
    every: int
    data: object  # the split (pipeline.data.datasets.Split)
    indices: list[int]
    references: LayerReferences
    layers: dict[str, torch.nn.Module]

    @classmethod
    def of(cls, loaded: LoadedRun, split: str, every: int) -> "EvalPlan":
        data = loaded.dataset.split(split)
        references = LayerReferences.find(loaded.dataset.root)
        with torch.random.fork_rng(devices=[]):  # a layer with a grid of its own probes it at jittered points:
            torch.manual_seed(0)  # the same points on every rank and in every evaluation
            layers = evaluated_layers(loaded, references)
        return cls(split, every, data, list(range(0, len(data), every)), references, layers)


def _views(loaded: LoadedRun, plan: EvalPlan, chunk: int, mask_threshold: float, rendezvous: Rendezvous,
           show_progress: bool) -> Iterator[tuple[dict, dict[str, bytes]]]:
    """Each evaluated image's scores and files (name -> PNG bytes), in order, on rank 0 (the ranks take turns,
    :meth:`Rendezvous.in_turns`); every rank must iterate it to the end."""
    def one_view(i: int) -> tuple[dict, dict[str, bytes]]:
        return _evaluate_view(loaded, plan, i, chunk, mask_threshold)

    yield from progress(rendezvous.in_turns(plan.indices, one_view), f"eval {plan.split}", enabled=show_progress,
                        total=len(plan.indices))


def _evaluate_view(loaded: LoadedRun, plan: EvalPlan, i: int, chunk: int, mask_threshold: float
                   ) -> tuple[dict, dict[str, bytes]]:
    ds, data = loaded.dataset, plan.data
    time_value = time_of(data, i)
    start = time.perf_counter()
    result = render_view(loaded, data.cameras, i, time_value, chunk)
    render_seconds = time.perf_counter() - start
    target = data.colors(i, ds.background)
    name = data.names[i]
    files = {f"{name}_rgb.png": encode_rgb(result.rgb),
             f"{name}_depth.png": encode_rgb(colorize_depth(result.depth, ds.near, ds.far)),
             f"{name}_opacity.png": encode_rgb(result.opacity.expand(*result.opacity.shape[:-1], 3))}
    error = mse(result.rgb, target)
    entry = {"name": name, "psnr": mse_to_psnr(error), "mse": error, "ssim": ssim(result.rgb, target),
             "ssim_valid": ssim(result.rgb, target, "valid"), "render_seconds": round(render_seconds, 4)}
    if time_value is not None:
        entry["time"] = time_value
        rendered = held_time(time_value, loaded.time_range)
        if rendered != time_value:
            entry["rendered_time"] = rendered
    if plan.layers:
        entry.update(_evaluate_layers(files, loaded, plan.layers, plan.references, data, i, time_value, result,
                                      chunk, mask_threshold))
    return entry, files


def _write_evaluation(out: Path, loaded: LoadedRun, plan: EvalPlan, views: Iterator[tuple[dict, dict[str, bytes]]],
                      mask_threshold: float) -> dict:
    per_image, start = [], time.perf_counter()
    for entry, files in views:
        for name, content in files.items():
            atomic_write_bytes(out / name, content)
        per_image.append(entry)
    data, split = plan.data, plan.split
    height, width = data.images.shape[1:3]
    metrics = {
        "split": split, "psnr": float(np.mean([e["psnr"] for e in per_image])),
        "ssim": float(np.mean([e["ssim"] for e in per_image])),
        "psnr_pooled": pooled_psnr([e["mse"] for e in per_image]),
        "ssim_valid": float(np.mean([e["ssim_valid"] for e in per_image])), "protocol": METRIC_PROTOCOL,
        "num_images": len(per_image),
        "every": plan.every, "resolution": [int(width), int(height)], "step": loaded.step,
        "times_held_to": None if loaded.time_range is None else list(loaded.time_range),
        "render_steps_per_cell": getattr(loaded.model, "render_steps_per_cell", None),
        "seconds_per_image": round((time.perf_counter() - start) / len(per_image), 3),
        # the full render alone, without scoring, writing or the other layers (what a frame costs to view)
        "render_seconds_per_image": round(float(np.mean([e["render_seconds"] for e in per_image])), 3),
        "per_image": per_image,
    }
    if plan.layers:
        metrics.update(layer_metrics(per_image, plan.references, set(plan.layers), mask_threshold))
    if data.times is not None:  # dynamic data: how the error moves through the clip
        from pipeline.plots import plot_curves

        timed = sorted((e["time"], e["psnr"]) for e in per_image)
        plot_curves(out / "psnr_vs_time.png", {f"{loaded.config.model} ({split})": tuple(map(list, zip(*timed)))},
                    title=f"{split} PSNR over time", xlabel="time")
        metrics["psnr_vs_time"] = "psnr_vs_time.png"
    atomic_write_json(out / "metrics.json", metrics)
    return metrics
