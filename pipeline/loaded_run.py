"""A trained run loaded for rendering, and one view rendered from it: what every rendering command shares
(``vidnerf eval`` in :mod:`pipeline.evaluate`, ``render-orbit`` in :mod:`pipeline.render`, ``export``, the
viewer): the checks and lock before any work, the run on every rank of a torchrun group, the view's time held
to the trained ones where asked, and the depth colour map.

Images are rendered in chunks of rays (bounded memory at any resolution) without gradients. Depth maps are
``D = sum_i w_i t_i`` (camera z-depth), shown with the turbo colour map between the dataset's near and far.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, image_rays
from models import fused
from models.registry import build_model
from models.rendering import RenderOutput, render_chunked
from pipeline.data.datasets import Dataset
from pipeline.distributed import Rendezvous, process_group
from pipeline.outputs import locked
from pipeline.run import load_checkpoint, load_weights
from pipeline.train_config import TrainConfig, read_run_config, resolve_device, run_dataset

DEFAULT_CHUNK = 8192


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


def colorize_depth(depth: Tensor, near: float, far: float) -> Tensor:
    """``[H, W, 1]`` values (z-depth, a deformation's size) -> ``[H, W, 3]`` turbo colours (near = blue,
    far = red)."""
    from matplotlib import colormaps

    normalized = ((depth[..., 0] - near) / (far - near)).clamp(0, 1).numpy()
    return torch.from_numpy(colormaps["turbo"](normalized)[..., :3].astype(np.float32))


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
