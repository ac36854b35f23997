"""``vidnerf train``: fit a radiance field to a posed dataset with random ray batches.

A run folder holds ``config.json`` (every value needed to reproduce the run), ``train_log.jsonl`` (one line per
logged step: step, seconds, loss, psnr, lr) and ``checkpoint.pt`` (model, optimiser, step, elapsed seconds and
the batch generator's state, so a resumed run continues exactly where it stopped). Checkpoints are written to a
temporary file and renamed, so a kill during a save leaves the previous one intact; they come every
``checkpoint_every`` steps or ``checkpoint_minutes`` minutes, whichever is first, and on Ctrl-C, SIGTERM or SIGHUP.

A run folder is locked while a command writes into it (:mod:`pipeline.outputs`). ``--overwrite`` keeps the old run
(moved aside to ``.previous-run/``) until the new one has saved its first checkpoint, so a new run that fails at
step 1 leaves the old one as it was; a new folder whose run never reached a checkpoint is removed again.
``--resume`` continues the same run: the same total steps and schedule unless ``--steps``/``--max-minutes`` extend
it (recorded in ``config.json``), and flags that contradict the run's ``config.json`` are refused.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

from geometry.errors import InputError, Interrupted, RunError
from models import fused
from models.hardware import cpu_record
from models.registry import ModelConfig, build_model, describe
from pipeline.data.datasets import Dataset, load_dataset, sample_batch
from pipeline.distributed import TrainSync, check_devices, process_group, split
from pipeline.io import atomic_write_json
from pipeline.metrics import mse_to_psnr
from pipeline.outputs import (
    check_output,
    check_output_path,
    locked,
    owned,
    user_entries,
    vidnerf_version,
    write_marker,
)
from pipeline.progress import progress
from pipeline.run import (
    CHECKPOINT,
    LOG,
    half_run,
    kept_message,
    load_checkpoint,
    load_weights,
    old_run_kept_until_first_checkpoint,
    restore_previous,
    resume_config,
    run_artifacts,
    save_checkpoint,
    truncate_log,
)


@dataclass(frozen=True)
class TrainConfig:
    data: str
    model: str = "nerf"
    preset: str | None = None  # None: the model's default preset
    model_overrides: dict = field(default_factory=dict)
    steps: int = 20000
    max_minutes: float | None = None
    batch_rays: int | None = None  # None: the preset's
    lr: float | None = None  # None: the preset's
    lr_final: float | None = None  # decay from lr to lr_final over the steps or --max-minutes; None: preset
    seed: int = 0
    device: str = "auto"
    downscale: int = 1
    background: str = "auto"
    # RGBA data: each training ray is composited over its own random colour (instant-ngp's trick), so the
    # field cannot explain the background with free "background-coloured fog", which the occupancy grid then
    # could not prune. Evaluation keeps the fixed --background. None: the preset's (on for the occupancy models;
    # off for the MLPs, which trained on the fixed background in their papers, see models.presets).
    random_background: bool | None = None
    holdout_times: int = 0  # > 0: every such training frame (in time order) is held out, see hold_out_times
    target_samples: int | None = None  # occupancy models: rays per batch adapt to this many samples; preset's
    log_every: int = 25
    checkpoint_every: int = 500
    checkpoint_minutes: float = 2.0  # also a checkpoint after this much training time since the last one
    schedule_minutes: float | None = None  # the lr decays over this many minutes (None: --max-minutes or steps)
    # a trained run's resolved model settings (read_run_config fills it from config.json; ModelConfig.saved)
    model_saved: dict | None = None

    def with_preset_defaults(self) -> "TrainConfig":
        """The same config with every ``None`` filled from the model preset (what config.json records)."""
        values = self.model_config.resolved()
        keys = ("batch_rays", "lr", "lr_final", "target_samples", "random_background")
        filled = {k: values.get(k) for k in keys if getattr(self, k) is None}
        return TrainConfig(**{**asdict(self), **filled, "preset": self.model_config.preset_name})

    def validate(self, world: int = 1) -> None:
        """InputError for a setting that cannot be used; ``world``: the processes the batch is split over."""
        if None in (self.batch_rays, self.lr, self.lr_final):
            raise InputError("internal: call with_preset_defaults() before validate()")
        if self.steps < 1 or self.batch_rays < 1 or self.log_every < 1 or self.checkpoint_every < 1:
            raise InputError("--steps, --batch-rays and the log/checkpoint intervals must be at least 1")
        if not (self.lr > 0 and self.lr_final > 0):
            raise InputError(f"learning rates must be positive, got lr={self.lr} lr_final={self.lr_final}")
        for name in ("max_minutes", "schedule_minutes", "checkpoint_minutes"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise InputError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        resolve_device(self.device)  # --downscale: load_dataset checks it before reading an image
        if self.holdout_times < 0:
            raise InputError(f"--holdout-times must be 0 (off) or at least 2, got {self.holdout_times}")
        self.model_config.resolved()
        per_rank(self, world)

    @property
    def model_config(self) -> ModelConfig:
        return ModelConfig(self.model, self.preset, dict(self.model_overrides), self.model_saved)


def per_rank(config: TrainConfig, world: int) -> TrainConfig:
    """The config one of ``world`` processes trains with: ``batch_rays`` and ``target_samples`` are global
    figures, split evenly over the processes (InputError when ``world`` does not divide them)."""
    if world == 1:
        return config
    samples = config.target_samples and split(config.target_samples, world, "the preset's target_samples")
    return replace(config, batch_rays=split(config.batch_rays, world, "--batch-rays"), target_samples=samples)


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when present), ``cpu`` or ``cuda``; InputError for another name or a missing GPU."""
    if name not in ("auto", "cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but no CUDA GPU is available; use --device auto or cpu")
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def training_progress(config: TrainConfig, step: int, seconds: float) -> float:
    """How far training is, in [0, 1]: by steps, or by time when --max-minutes (or an explicit
    ``schedule_minutes``, so a run can stop early and be resumed on the same schedule) would end it first."""
    minutes = config.schedule_minutes or config.max_minutes
    by_time = seconds / (60 * minutes) if minutes else 0.0
    return min(1.0, max(step / config.steps, by_time))


def learning_rate(config: TrainConfig, progress: float) -> float:
    """Exponential decay from ``lr`` to ``lr_final`` over training (``progress`` in [0, 1])."""
    return config.lr * (config.lr_final / config.lr) ** progress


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


def read_run_config(run: Path) -> TrainConfig:
    path = Path(run) / "config.json"
    if not path.exists():
        raise InputError(f"{run} is not a training run (no config.json)")
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path} is not a vidnerf run config ({error})") from None
    try:
        # the model is rebuilt from what the run recorded, not from today's preset (see ModelConfig.saved); a
        # setting added since the run was written takes its default (the behaviour before it)
        return TrainConfig(**{**payload["train"], "model_saved": payload.get("model", {}).get("resolved")})
    except TypeError as error:  # settings this version does not know: a newer vidnerf wrote it
        written = payload.get("vidnerf", "a version before 0.1.0") if isinstance(payload, dict) else "?"
        raise InputError(f"{path} was written by vidnerf {written} and names settings vidnerf {vidnerf_version()} "
                         f"does not know ({error}); use that version, or train again") from None
    except (KeyError, AttributeError) as error:
        raise InputError(f"{path} is not a vidnerf run config (no {error})") from None


@dataclass
class TrainState:
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    step: int = 0
    seconds: float = 0.0
    batch_rays: int = 0  # rays in the next batch (adapts when the config has target_samples)

    def checkpoint(self) -> dict:
        return {"step": self.step, "seconds": self.seconds, "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                # stratified sampling draws from torch's global generator: restore it too
                "torch_rng": torch.get_rng_state(), "batch_rays": self.batch_rays}


def _init_state(config: TrainConfig, dataset: Dataset, device: torch.device, run: Path, resume: bool,
                sync: TrainSync | None = None) -> TrainState:
    sync = sync or TrainSync()  # one process (bench/step_profile.py calls this directly)
    if device.type == "cpu":  # builds the fused plane kernel if needed: before the clock starts
        fused.flush_denormals()
    torch.manual_seed(config.seed)
    model = build_model(config.model_config, dataset.aabb).to(device)
    preset = config.model_config.resolved()  # presets that name Adam's betas/eps override make_adam's defaults
    optimizer = make_adam(model.parameters(), config.lr, **{
        name: preset[key] for key, name in (("adam_betas", "betas"), ("adam_eps", "eps")) if key in preset})
    generator = torch.Generator().manual_seed(sync.seed_this_rank(config.seed))  # the same model, own rays
    state = TrainState(model, optimizer, generator, batch_rays=config.batch_rays)
    if resume:
        saved = load_checkpoint(run, device)
        load_weights(model, saved["model"], run)
        load_weights(optimizer, saved["optimizer"], run, "optimizer")
        rng = sync.resumed_rng(saved, config.seed)
        generator.set_state(rng["generator"].cpu())
        torch.set_rng_state(rng["torch_rng"].cpu())
        state.step, state.seconds = int(saved["step"]), float(saved["seconds"])
        state.batch_rays = sync.local_batch(int(saved["batch_rays"]))
    return state


def training_background(config: TrainConfig, dataset: Dataset, num_rays: int, generator: torch.Generator) -> Tensor:
    """``[R, 3]`` random colours for RGBA data with ``random_background``, else the dataset's ``[3]``."""
    if config.random_background and dataset.split("train").has_alpha:
        return torch.rand(num_rays, 3, generator=generator)
    return dataset.background


def _train_step(state: TrainState, config: TrainConfig, dataset: Dataset, device: torch.device,
                sync: TrainSync | None = None) -> tuple[float, float]:
    sync = sync or TrainSync()  # one process (bench/step_profile.py calls this directly)
    background = training_background(config, dataset, state.batch_rays, state.generator)
    rays, target = sample_batch(dataset.split("train"), dataset, state.batch_rays, state.generator, background)
    rays, target, background = rays.map(lambda t: t.to(device)), target.to(device), background.to(device)
    progress = training_progress(config, state.step, state.seconds)
    for group in state.optimizer.param_groups:
        group["lr"] = learning_rate(config, progress)
    model = state.model
    sync.before_step(model, state.step, progress)  # e.g. occupancy-grid refresh, a loss weight's ramp
    out = model(rays, randomized=True, background=background, generator=None)
    losses = model.losses(out, target)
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
    if config.target_samples and out.samples_per_ray is not None:
        # Constant work per step (instant-ngp's trick): many rays once empty space is skipped, few before.
        per_ray = max(float(out.samples_per_ray.mean()), 1.0)
        state.batch_rays = int(min(max(config.target_samples / per_ray, 256), 8 * config.batch_rays))
    return float(loss.detach()), float(mse.detach())


def _write_config(run: Path, config: TrainConfig, dataset: Dataset, sync: TrainSync) -> None:
    atomic_write_json(run / "config.json", {
        "train": recorded_settings(config),
        "model": describe(config.model_config),
        "dataset": {"format": dataset.format, "near": dataset.near, "far": dataset.far,
                    "aabb": dataset.aabb.tolist(), "splits": {k: len(v) for k, v in dataset.splits.items()},
                    "resolution": list(dataset.split("train").images.shape[1:3][::-1])},
        "torch": torch.__version__, "threads": torch.get_num_threads(), "vidnerf": vidnerf_version(),
        "plane_kernel": fused.kernel_name(),  # the same numbers; the speed differs
        "cpu": cpu_record(),  # the CPU and the flags that set its speed (and precision choices)
        **sync.record(config),  # several processes: how many, the backend, the per-process batch
    })


def recorded_settings(config: TrainConfig) -> dict:
    """What config.json's ``train`` holds of a config (``model_saved`` is its ``model.resolved``)."""
    return {k: v for k, v in asdict(config).items() if k != "model_saved"}


def _record_resume(run: Path, config: TrainConfig, step: int, changed: dict) -> None:
    """config.json keeps the run's settings as they now are, and a line per resume that changed any."""
    path = run / "config.json"
    payload = json.loads(path.read_text())
    payload["train"] = recorded_settings(config)
    payload.setdefault("resumed", []).append({"at_step": step, "changed": changed})
    atomic_write_json(path, payload)


def _check_run_folder(run: Path, overwrite: bool) -> None:
    """A plain (not --resume) train into an existing folder: a trained run needs --overwrite; a half-run
    (no checkpoint ever saved) or a folder without user content is free."""
    if overwrite or half_run(run):
        return
    if (run / CHECKPOINT).exists():
        raise InputError(f"--out {run} holds a trained run; continue it with --resume, replace it with --overwrite, "
                         f"or choose another folder")
    check_output(run, overwrite)


def train(config: TrainConfig, run: Path, resume: bool = False, overwrite: bool = False,
          show_progress: bool = True, given: set[str] | None = None) -> dict:
    """Train (or resume) into ``run``; returns a summary (steps, seconds, last PSNR, rays/s).

    ``given``: the settings the user named (the CLI's flags); with ``resume`` the others come from the run's
    config.json. ``None`` (a library call): ``steps`` and ``max_minutes`` are taken from ``config``.

    Under torchrun (``WORLD_SIZE`` > 1, see docs/DISTRIBUTED.md) every process calls this: rank 0 does all of
    the above and alone writes into ``run``; the others wait for it, then train beside it (:func:`_follow`)."""
    with process_group() as group:
        sync = TrainSync(group)
        if not sync.is_main:
            return _follow(Path(run), resume, sync)
        try:
            return _train_main(config, Path(run), resume, overwrite, show_progress, given, sync)
        except BaseException as error:
            sync.abort(error)  # before training started: the other ranks stop with this error, not a timeout
            raise


def _train_main(config: TrainConfig, run: Path, resume: bool, overwrite: bool, show_progress: bool,
                given: set[str] | None, sync: TrainSync) -> dict:
    if resume and overwrite:
        raise InputError("--resume continues a run and --overwrite replaces it; use one of them")
    given = {"steps", "max_minutes"} if given is None else set(given)
    if resume:
        if not (run / "config.json").is_file():
            raise InputError(f"--resume: {run} is not a training run (no config.json); train without --resume first")
        if "data" not in given:
            config = replace(config, data=read_run_config(run).data)
    else:
        config = config.with_preset_defaults()
        config.validate(sync.world)
    check_output_path(run, overwrite, [config.data])
    try:
        run.mkdir(parents=True)
        created = True
    except FileExistsError:
        created = False
    try:
        with locked(run, "train"):
            try:
                return _train_locked(config, run, resume, overwrite, show_progress, given, created, sync)
            except BaseException:
                if created and not (run / CHECKPOINT).exists():
                    shutil.rmtree(run, ignore_errors=True)  # our own folder (we hold its lock) and no checkpoint
                raise
    except InputError:
        if created and run.is_dir() and not any(run.iterdir()):
            run.rmdir()  # made by us a moment ago, and nothing else has written there
        raise


def _train_locked(config: TrainConfig, run: Path, resume: bool, overwrite: bool, show_progress: bool,
                  given: set[str], created: bool, sync: TrainSync) -> dict:
    restore_previous(run)
    changed = {}
    if resume:
        config, changed = resume_config(read_run_config(run), config, given)
        config.validate(sync.world)
    elif not created:
        _check_run_folder(run, overwrite)
    dataset, device = _data_and_device(config, sync)
    state = _init_state(per_rank(config, sync.world), dataset, device, run, resume, sync)
    if resume:
        if state.step >= config.steps or (config.max_minutes and state.seconds >= 60 * config.max_minutes):
            raise InputError(f"{run} already finished (step {state.step} of {config.steps}, {state.seconds / 60:.1f} "
                             f"minutes); give --steps or --max-minutes beyond that to train further")
        truncate_log(run, state.step)
        if changed:
            _record_resume(run, config, state.step, changed)
        sync.start(config)
        return _loop(state, per_rank(config, sync.world), dataset, device, run, show_progress, sync)
    # the marker (--overwrite may clear the folder) only where nothing but runs lives
    ours = created or owned(run) or not set(user_entries(run)) - set(run_artifacts(run))
    with old_run_kept_until_first_checkpoint(run, replacing=bool(run_artifacts(run))) as commit:
        if ours and not owned(run):
            write_marker(run, "train")
        _write_config(run, config, dataset, sync)
        sync.start(config)
        return _loop(state, per_rank(config, sync.world), dataset, device, run, show_progress, sync, commit)


def _data_and_device(config: TrainConfig, sync: TrainSync) -> tuple[Dataset, torch.device]:
    dataset = load_dataset(Path(config.data), config.downscale, config.background, config.holdout_times)
    if config.model_config.spec.dynamic and not dataset.has_times:
        raise InputError(f"--model {config.model} is dynamic but {config.data} has no frame times; train a static "
                         f"model (--model fast or nerf) or give every frame a 'time' in [0, 1]")
    device = resolve_device(config.device)
    check_devices(device, sync.group)
    return dataset, device


def _follow(run: Path, resume: bool, sync: TrainSync) -> dict:
    """A rank other than 0: once rank 0 has prepared ``run`` (and, resuming, checked its checkpoint), train the
    config it sends beside it. Writes nothing: no lock, no log, no checkpoint."""
    config = sync.wait_for_start()
    dataset, device = _data_and_device(config, sync)
    local = per_rank(config, sync.world)
    return _loop(_init_state(local, dataset, device, run, resume, sync), local, dataset, device, run, False, sync)


def _loop(state: TrainState, config: TrainConfig, dataset: Dataset, device: torch.device, run: Path,
          show_progress: bool, sync: TrainSync, on_checkpoint=lambda: None) -> dict:
    """Train from ``state`` to the end of ``config`` (this process's share of the batch); rank 0 alone writes."""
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

    def save(gather: bool = True) -> None:  # gather: a collective, every rank saves at the same step
        payload = sync.checkpoint(state.checkpoint(), gather)
        if sync.is_main:
            save_checkpoint(run, payload)
            on_checkpoint()
        saved_at[:] = [time.perf_counter(), state.step]

    psnr, log = float("nan"), open(run / LOG if sync.is_main else os.devnull, "a")
    try:
        while state.step < config.steps:
            rays_seen += state.batch_rays * sync.world
            loss, mse = _train_step(state, config, dataset, device, sync)
            state.step += 1
            state.seconds = start_seconds + time.perf_counter() - clock
            bar.update(int(min(state.seconds, limit)) - bar.n if by_time else 1)
            if state.step % config.log_every == 0 or state.step == config.steps:
                psnr = mse_to_psnr(mse)
                log.write(json.dumps({"step": state.step, "seconds": round(state.seconds, 3), "loss": loss,
                                      "psnr": psnr, "lr": state.optimizer.param_groups[0]["lr"],
                                      "batch_rays": state.batch_rays * sync.world}) + "\n")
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
            save(gather=False)  # the other ranks are stopping too, each at its own point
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
