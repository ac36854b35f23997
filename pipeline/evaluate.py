"""``vidnerf eval``: render a trained run's split, score it (PSNR, pooled PSNR, SSIM, a decomposition's layers
and mask), keep the images and ``metrics.json``. Loading the run and rendering a view are
:mod:`pipeline.loaded_run`'s, which every rendering command shares.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import InputError
from models.layers import layer_renderer, layers_of
from models.rendering import RenderOutput
from pipeline.data.datasets import Dataset
from pipeline.data.images import encode_rgb
from pipeline.data.references import LayerReferences
from pipeline.distributed import Rendezvous
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.loaded_run import (
    DEFAULT_CHUNK,
    LoadedRun,
    colorize_depth,
    held_time,
    on_every_rank,
    render_view,
    run_for_rendering,
    shared_run,
    time_of,
    trained_time_range,
    with_render_steps,
)
from pipeline.metrics import iou_and_f1, mask_scores, mse, mse_to_psnr, pooled_psnr
from pipeline.outputs import staged_output
from pipeline.progress import progress

DEFAULT_MASK_THRESHOLD = 0.5  # a pixel is dynamic where the decomposition's mask exceeds this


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

    def prepared(loaded: LoadedRun) -> LoadedRun:  # the render step and held times asked for
        with_render_steps(loaded, render_steps_per_cell)
        return replace(loaded, time_range=trained_time_range(loaded.dataset)) if hold_times else loaded

    def main(rendezvous: Rendezvous) -> dict:
        with run_for_rendering(run, "eval", device, chunk) as loaded:
            loaded = prepared(loaded)
            loaded.dataset.split(split)  # an unknown split: its error before any output
            with staged_output(Path(run) / "eval" / split, "eval", overwrite=True) as out:
                rendezvous.start(shared_run(loaded))
                plan = EvalPlan.of(loaded, split, every)
                views = _views(loaded, plan, chunk, mask_threshold, rendezvous, show_progress)
                return _write_evaluation(out, loaded, plan, views, mask_threshold)

    def follow(loaded: LoadedRun, rendezvous: Rendezvous) -> None:
        loaded = prepared(loaded)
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
