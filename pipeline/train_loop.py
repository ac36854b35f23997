"""The step loop of ``vidnerf train``: the model and optimiser state, one step (a random ray batch, the losses,
the gradients averaged over the processes, Adam), and the loop that logs, checkpoints and stops on the budget.
The run folder around it (locks, ``--overwrite``, ``--resume``) is :mod:`pipeline.train`'s."""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor

from geometry import RayBundle
from geometry.errors import InputError, Interrupted, RunError
from models import fused
from models.registry import build_model
from pipeline.data.datasets import Dataset, jitter_times, sample_batch, whole_batch
from pipeline.data.error_map import DrawnBatch, ErrorMap, mixed_draw
from pipeline.distributed import TrainSync, batch_seed
from pipeline.metrics import mse_to_psnr
from pipeline.progress import progress
from pipeline.run import LOG, kept_message, load_weights, save_checkpoint
from pipeline.train_config import TrainConfig, learning_rate, time_jitter, training_progress


def make_adam(parameters, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
              ) -> torch.optim.Adam:
    """Adam with the fused kernel (one pass over each tensor instead of a dozen: on a 9M-parameter plane field
    0.03 s a step against 0.12 s on one CPU core); the same update, falling back to the default where fused is
    not available. ``betas``/``eps`` come from the model preset (grid models may want instant-ngp's)."""
    parameters, options = list(parameters), dict(lr=lr, betas=tuple(betas), eps=eps)
    try:
        return torch.optim.Adam(parameters, **options, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(parameters, **options)


@dataclass
class TrainState:
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    step: int = 0
    seconds: float = 0.0
    batch_rays: int = 0  # rays in the next batch over all processes (adapts when the config has target_samples)
    error_map: ErrorMap | None = None  # with error_sampling: where the batches lean (the same on every process)

    def checkpoint(self) -> dict:
        # no random state: every draw of a step comes from generators seeded by (seed, step), see batch_seed
        return {"step": self.step, "seconds": self.seconds, "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(), "batch_rays": self.batch_rays,
                **({"error_map": self.error_map.state_dict()} if self.error_map is not None else {})}


def init_state(config: TrainConfig, dataset: Dataset, device: torch.device, saved: dict | None = None,
               run: Path | None = None) -> TrainState:
    """The model and optimiser built from ``config`` (seeded: the same in every process), or continuing from
    ``saved``, a checkpoint of ``run``."""
    if device.type == "cpu":  # builds the fused plane kernel if needed: before the clock starts
        fused.flush_denormals()
    torch.manual_seed(config.seed)
    model = build_model(config.model_config, dataset.aabb).to(device)
    preset = config.model_config.resolved()  # presets that name Adam's betas/eps override make_adam's defaults
    optimizer = make_adam(model.parameters(), config.lr, **{
        name: preset[key] for key, name in (("adam_betas", "betas"), ("adam_eps", "eps")) if key in preset})
    state = TrainState(model, optimizer, batch_rays=config.batch_rays)
    if config.error_sampling:
        if model.ray_patch > 1:
            raise InputError("--error-sampling draws single rays; it cannot be used with ray patches "
                             f"(robust_patch {model.ray_patch}): set one of them off")
        state.error_map = ErrorMap.for_cameras(dataset.split("train").cameras)
    if saved is not None:
        load_weights(model, saved["model"], run)
        load_weights(optimizer, saved["optimizer"], run, "optimizer")
        state.step, state.seconds = int(saved["step"]), float(saved["seconds"])
        state.batch_rays = int(saved["batch_rays"])  # the global batch (checkpoints of any world size)
        if state.error_map is not None and "error_map" in saved:  # else it starts afresh (a run resumed with it)
            state.error_map.load_state_dict(saved["error_map"])
    return state


def training_background(config: TrainConfig, dataset: Dataset, num_rays: int, generator: torch.Generator) -> Tensor:
    """``[R, 3]`` random colours for RGBA data with ``random_background`` (for any data with
    ``opaque_random_background`` too), else the dataset's ``[3]``."""
    if config.random_background and (dataset.split("train").has_alpha or config.opaque_random_background):
        return torch.rand(num_rays, 3, generator=generator)
    return dataset.background


def training_batch(state: TrainState, config: TrainConfig, dataset: Dataset, sync: TrainSync
                   ) -> tuple[RayBundle, Tensor, Tensor, DrawnBatch | None]:
    """This process's share of step ``state.step``'s batch: rays (each with its march jitter), target colours
    ``[R, 3]``, background (``[R, 3]`` or ``[3]``) and, with an error map, the whole batch's pixels (what the
    map's update and the losses need).

    The whole batch is a function of (seed, step) alone (and the error map, the same on every process), drawn
    alike by every process, which keeps its slice: so a run's rays do not depend on how many processes share it,
    a resumed run draws what it would have drawn, and with ``target_samples`` off N processes train on exactly
    one process's batches. It holds ``state.batch_rays`` rounded down to whole shares of whole patches (at
    least one each)."""
    patch = state.model.ray_patch
    num_rays = whole_batch(state.batch_rays, sync.world * patch * patch)
    generator = torch.Generator().manual_seed(batch_seed(config.seed, state.step))
    background = training_background(config, dataset, num_rays, generator)
    split, drawn = dataset.split("train"), None
    if state.error_map is not None:
        drawn = mixed_draw(state.error_map, num_rays, config.error_sampling, generator)
    rays, target = sample_batch(split, dataset, num_rays, generator, background, patch,
                                None if drawn is None else (drawn.camera_indices, drawn.pixels))
    if config.time_jitter and rays.times is not None:  # drawn after the rest: without it a batch is what it was
        jitter = time_jitter(config, training_progress(config, state.step, state.seconds))
        rays = replace(rays, times=jitter_times(rays.times, jitter, generator))
    share = sync.share(num_rays)
    if background.ndim == 2:
        background = background[share]
    return rays[share], target[share], background, drawn


def train_step(state: TrainState, config: TrainConfig, dataset: Dataset, device: torch.device,
               sync: TrainSync | None = None) -> tuple[float, float]:
    sync = sync or TrainSync()  # one process (bench/step_profile.py calls this directly)
    rays, target, background, drawn = training_batch(state, config, dataset, sync)
    rays, target, background = rays.map(lambda t: t.to(device)), target.to(device), background.to(device)
    # what else draws at random in a step (an occupancy grid's probes, a loss's random times): (seed, step) too
    torch.manual_seed(batch_seed(config.seed, state.step, stream=1))
    progress = training_progress(config, state.step, state.seconds)
    for group in state.optimizer.param_groups:
        group["lr"] = learning_rate(config, progress)
    model = state.model
    sync.before_step(model, state.step, progress)  # e.g. occupancy-grid refresh, a loss weight's ramp
    out = model(rays, randomized=True, background=background, generator=None)
    uniform = None if drawn is None else ~drawn.by_error[sync.share(len(drawn.by_error))].to(device)
    losses = model.losses(out, target, uniform)
    mse, loss = losses["rgb"], sum(losses.values())
    finite = bool(torch.isfinite(loss))
    if not sync.all_finite(finite):
        value = float(loss.detach()) if not finite else "non-finite in another process"
        raise RunError(f"loss became {value} at step {state.step + 1}: lower --lr (now {config.lr}) "
                       f"or check the data")
    state.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    sync.average_gradients(model.parameters())
    state.optimizer.step()
    if drawn is not None:
        errors = sync.whole_batch(model.ray_errors(out, target).float(), len(drawn.by_error))
        state.error_map.update(drawn.camera_indices, drawn.pixels, errors.cpu())
    if config.target_samples and out.samples_per_ray is not None:
        # Constant work per step (instant-ngp's trick): many rays once empty space is skipped, few before.
        per_ray = max(sync.mean(float(out.samples_per_ray.mean())), 1.0)
        state.batch_rays = int(min(max(config.target_samples / per_ray, 256), 8 * config.batch_rays))
    return float(loss.detach()), float(mse.detach())


def run_loop(state: TrainState, config: TrainConfig, dataset: Dataset, device: torch.device, run: Path,
             show_progress: bool, sync: TrainSync, on_checkpoint=lambda: None, lock=None) -> dict:
    """Train from ``state`` to the end of ``config`` (this process's share of each batch); rank 0 alone writes."""
    sync.start_model(state.model)
    limit = math.inf if config.max_minutes is None else config.max_minutes * 60
    start_step, start_seconds, clock, rays_seen = state.step, state.seconds, time.perf_counter(), 0
    # With --max-minutes the bar counts seconds of the budget (its ETA is the budget's, not that of 10^7 steps)
    by_time = math.isfinite(limit)
    bar = progress(None, f"train {config.model}", enabled=show_progress,
                   total=round(limit) if by_time else config.steps,
                   initial=round(state.seconds) if by_time else state.step)
    if by_time:
        bar.unit = "s"
    saved_at = [time.perf_counter(), start_step]

    def save() -> None:
        payload = sync.checkpoint(state.checkpoint())
        if sync.is_main:
            save_checkpoint(run, payload)
            on_checkpoint()
        saved_at[:] = [time.perf_counter(), state.step]

    psnr, log = float("nan"), open(run / LOG if sync.is_main else os.devnull, "a")
    try:
        while state.step < config.steps:
            rays_seen += whole_batch(state.batch_rays, sync.world * state.model.ray_patch ** 2)
            with lock or contextlib.nullcontext():  # a viewer (train --view) renders between steps
                loss, mse = train_step(state, config, dataset, device, sync)
            state.step += 1
            state.seconds = start_seconds + time.perf_counter() - clock
            bar.update(int(min(state.seconds, limit)) - bar.n if by_time else 1)
            if state.step % config.log_every == 0 or state.step == config.steps:
                psnr = mse_to_psnr(mse)
                log.write(json.dumps({"step": state.step, "seconds": round(state.seconds, 3), "loss": loss,
                                      "psnr": psnr, "lr": state.optimizer.param_groups[0]["lr"],
                                      "batch_rays": state.batch_rays}) + "\n")
                log.flush()
                bar.set_postfix_str(f"step {state.step}, PSNR {psnr:.2f} dB")
            due = (state.step % config.checkpoint_every == 0
                   or time.perf_counter() - saved_at[0] >= 60 * config.checkpoint_minutes)
            state.seconds, due = sync.agree(state.seconds, due)  # rank 0's clock: every rank stops, saves alike
            if due:
                save()
            if state.seconds >= limit:
                break
    except KeyboardInterrupt as interrupt:
        if state.step > saved_at[1]:
            save()  # the other ranks are stopping too, each at its own point
        raise Interrupted(f"{interrupt or 'Ctrl-C'}; {kept_message(run, saved_at[1])}") from None
    except RunError as error:
        raise RunError(f"{error} ({kept_message(run, saved_at[1])})") from None
    finally:
        log.close()
        bar.close()
    save()
    rays = rays_seen
    elapsed = state.seconds - start_seconds
    return {"run": str(run), "step": state.step, "seconds": round(state.seconds, 1), "last_psnr": psnr,
            "rays_per_second": round(rays / elapsed, 1) if elapsed > 0 else None}
