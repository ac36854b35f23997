"""``vidnerf train``: fit a radiance field to a posed dataset with random ray batches.

A run folder holds ``config.json`` (every value needed to reproduce the run), ``train_log.jsonl`` (one line per
logged step: step, seconds, loss, psnr, lr) and ``checkpoint.pt`` (model, optimiser, step, elapsed seconds and
the batch size; every random draw of a step is seeded by the seed and the step, see
:func:`pipeline.train_loop.training_batch`, so a resumed run continues exactly where it stopped). Checkpoints are
written to a temporary file and renamed, so a kill during a save leaves the previous one intact; they come every
``checkpoint_every`` steps or ``checkpoint_minutes`` minutes, whichever is first, and on Ctrl-C, SIGTERM or SIGHUP.

A run folder is locked while a command writes into it (:mod:`pipeline.outputs`). ``--overwrite`` keeps the old run
(moved aside to ``.previous-run/``) until the new one has saved its first checkpoint, so a new run that fails at
step 1 leaves the old one as it was; a new folder whose run never reached a checkpoint is removed again.
``--resume`` continues the same run: the same total steps and schedule unless ``--steps``/``--max-minutes`` extend
it (recorded in ``config.json``), and flags that contradict the run's ``config.json`` are refused.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from dataclasses import replace
from pathlib import Path

import torch

from geometry.errors import InputError
from models import fused
from models.hardware import cpu_record
from models.registry import describe
from pipeline import train_loop
from pipeline.data.datasets import Dataset
from pipeline.distributed import TrainSync, check_devices, process_group
from pipeline.io import atomic_write_json
from pipeline.outputs import check_output, check_output_path, locked, owned, user_entries, vidnerf_version, write_marker
from pipeline.run import (
    CHECKPOINT,
    half_run,
    load_checkpoint,
    old_run_kept_until_first_checkpoint,
    restore_previous,
    resume_config,
    run_artifacts,
    truncate_log,
)
from pipeline.train_config import TrainConfig, read_run_config, recorded_settings, resolve_device, run_dataset

__all__ = ["TrainConfig", "read_run_config", "train"]

RESUMED = ("step", "seconds", "model", "optimizer", "batch_rays")  # what a resumed run takes from its checkpoint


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
          show_progress: bool = True, given: set[str] | None = None, view: dict | None = None) -> dict:
    """Train (or resume) into ``run``; returns a summary (steps, seconds, last PSNR, rays/s).

    ``given``: the settings the user named (the CLI's flags); with ``resume`` the others come from the run's
    config.json. ``None`` (a library call): ``steps`` and ``max_minutes`` are taken from ``config``.
    ``view``: serve the web viewer (:mod:`pipeline.viewer`) during training, rendering from the latest weights
    between steps: ``host``, ``port``, ``allow_remote``, and the callbacks ``announce(url)`` and
    ``on_start(viewer)``.

    Under torchrun (``WORLD_SIZE`` > 1, see docs/DISTRIBUTED.md) every process calls this: rank 0 does all of
    the above and alone writes into ``run``; the others wait for it, then train beside it (:func:`_follow`)."""
    with process_group() as group:
        sync = TrainSync(group)
        if not sync.is_main:
            return _follow(Path(run), resume, sync)
        try:
            return _train_main(config, Path(run), resume, overwrite, show_progress, given, sync, view)
        except BaseException as error:
            sync.abort(error)  # before training started: the other ranks stop with this error, not a timeout
            raise


def _train_main(config: TrainConfig, run: Path, resume: bool, overwrite: bool, show_progress: bool,
                given: set[str] | None, sync: TrainSync, view: dict | None = None) -> dict:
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
                return _train_locked(config, run, resume, overwrite, show_progress, given, created, sync, view)
            except BaseException:
                if created and not (run / CHECKPOINT).exists():
                    shutil.rmtree(run, ignore_errors=True)  # our own folder (we hold its lock) and no checkpoint
                raise
    except InputError:
        if created and run.is_dir() and not any(run.iterdir()):
            run.rmdir()  # made by us a moment ago, and nothing else has written there
        raise


def _train_locked(config: TrainConfig, run: Path, resume: bool, overwrite: bool, show_progress: bool,
                  given: set[str], created: bool, sync: TrainSync, view: dict | None) -> dict:
    restore_previous(run)
    changed = {}
    if resume:
        config, changed = resume_config(read_run_config(run), config, given)
        config.validate(sync.world)
    elif not created:
        _check_run_folder(run, overwrite)
    dataset, device = _data_and_device(config, sync)
    saved = load_checkpoint(run, device) if resume else None
    state = train_loop.init_state(config, dataset, device, saved, run)
    if resume:
        if state.step >= config.steps or (config.max_minutes and state.seconds >= 60 * config.max_minutes):
            raise InputError(f"{run} already finished (step {state.step} of {config.steps}, {state.seconds / 60:.1f} "
                             f"minutes); give --steps or --max-minutes beyond that to train further")
        truncate_log(run, state.step)
        if changed:
            _record_resume(run, config, state.step, changed)
        sync.start((config, {k: saved[k] for k in RESUMED} if sync.group.active else None))
        with _viewer(view, config, dataset, state, device) as lock:
            return train_loop.run_loop(state, config, dataset, device, run, show_progress, sync, lock=lock)
    # the marker (--overwrite may clear the folder) only where nothing but runs lives
    ours = created or owned(run) or not set(user_entries(run)) - set(run_artifacts(run))
    with old_run_kept_until_first_checkpoint(run, replacing=bool(run_artifacts(run))) as commit:
        if ours and not owned(run):
            write_marker(run, "train")
        _write_config(run, config, dataset, sync)
        sync.start((config, None))
        with _viewer(view, config, dataset, state, device) as lock:
            return train_loop.run_loop(state, config, dataset, device, run, show_progress, sync, commit, lock)


@contextlib.contextmanager
def _viewer(view: dict | None, config: TrainConfig, dataset: Dataset, state, device: torch.device):
    """With ``view``: the web viewer over the model being trained, for the length of the block; yields the lock
    the training loop holds around each step (None without a viewer)."""
    if not view:
        yield None
        return
    from pipeline.loaded_run import LoadedRun
    from pipeline.pacing import FairLock
    from pipeline.viewer import Viewer

    lock = FairLock()
    viewer = Viewer(LoadedRun(config, dataset, state.model, device, state.step), view.get("host", "127.0.0.1"),
                    view.get("port", 8080), view.get("allow_remote", False), lock=lock)
    view.get("announce", lambda url: None)(viewer.url)  # the CLI prints where to point the browser
    view.get("on_start", lambda viewer: None)(viewer)  # (bench/viewer.py: what the browser was shown)
    try:
        yield lock
    finally:
        viewer.stop()


def _data_and_device(config: TrainConfig, sync: TrainSync) -> tuple[Dataset, torch.device]:
    dataset = run_dataset(config)
    if config.model_config.spec.dynamic and not dataset.has_times:
        raise InputError(f"--model {config.model} is dynamic but {config.data} has no frame times; train a static "
                         f"model (--model fast or nerf) or give every frame a 'time' in [0, 1]")
    device = resolve_device(config.device)
    check_devices(device, sync.group)
    return dataset, device


def _follow(run: Path, resume: bool, sync: TrainSync) -> dict:
    """A rank other than 0: once rank 0 has prepared ``run`` (and, resuming, read its checkpoint), train the
    config (and from the checkpoint) it sends, beside it. Writes nothing: no lock, no log, no checkpoint."""
    config, saved = sync.wait_for_start()  # resuming: rank 0's checkpoint, so no other machine needs the run
    dataset, device = _data_and_device(config, sync)
    if saved is not None:
        saved = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in saved.items()}
    state = train_loop.init_state(config, dataset, device, saved, run)
    return train_loop.run_loop(state, config, dataset, device, run, False, sync)

