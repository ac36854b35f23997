"""The run folder's format: what ``vidnerf train`` writes into ``RUN/`` and how it is kept consistent.

- ``config.json``: every value needed to reproduce the run (written by :mod:`pipeline.train`);
- ``train_log.jsonl``: one line per logged step (step, seconds, loss, psnr, lr, batch_rays), never a step twice;
- ``checkpoint.pt``: model, optimiser, step, training seconds, the batch size; written atomically;
- ``.previous-run/``: an overwritten run, kept until the new run's first checkpoint;
- ``eval/<split>/``, ``orbit*``, ``camera*_sweep*``: what ``eval`` and ``render-orbit`` add.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import torch

from geometry.errors import InputError
from pipeline.io import atomic_write_bytes
from pipeline.outputs import PREVIOUS, owned, remove_path

CHECKPOINT = "checkpoint.pt"
LOG = "train_log.jsonl"


def save_checkpoint(run: Path, state: dict) -> None:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(run / CHECKPOINT, buffer.getvalue())


def load_checkpoint(run: Path, device: torch.device) -> dict:
    path = run / CHECKPOINT
    if not path.exists():
        raise InputError(f"{run} has no {CHECKPOINT} to resume or evaluate; train first")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
        missing = {"step", "seconds", "model", "optimizer", "batch_rays"} - set(state)
    except Exception as error:  # torch raises many types for truncated or foreign files
        raise InputError(f"{path} is corrupt or not a vidnerf checkpoint ({type(error).__name__}); "
                         f"restore a good copy or train again without --resume") from None
    if missing:
        raise InputError(f"{path} is incomplete (missing {', '.join(sorted(missing))}); train again")
    return state


def load_weights(module: torch.nn.Module, weights: dict, run: Path, what: str = "model") -> None:
    """``load_state_dict`` with a one-line error when the checkpoint is not of the model its config.json
    describes (a checkpoint copied from another run)."""
    try:
        module.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError) as error:
        detail = str(error).strip().splitlines()
        detail = next((line.strip() for line in detail if "size mismatch" in line or "Missing" in line), detail[0])
        raise InputError(f"{Path(run) / CHECKPOINT} does not match {Path(run) / 'config.json'} ({what}: "
                         f"{detail[:160]}); it belongs to another run: restore that run's config.json or train "
                         f"again") from None


# What a run writes into its folder; --overwrite moves exactly these aside, nothing else the user keeps there.
RUN_ARTIFACTS = ("config.json", LOG, CHECKPOINT, "eval")
RUN_ARTIFACT_PATTERNS = ("orbit*.mp4", "orbit*.json", "orbit*.png", "camera*_sweep*")


def run_artifacts(run: Path) -> list[Path]:
    run = Path(run)
    found = [run / name for name in RUN_ARTIFACTS if (run / name).exists()]
    return found + sorted({p for pattern in RUN_ARTIFACT_PATTERNS for p in run.glob(pattern)})


def restore_previous(run: Path) -> None:
    """Undo an --overwrite whose new run never saved a checkpoint (killed with SIGKILL, power loss): the
    previous run comes back. When the new run did save one, the previous run is dropped."""
    previous = run / PREVIOUS
    if not previous.is_dir():
        return
    if (run / CHECKPOINT).exists():
        shutil.rmtree(previous)
        return
    for path in run_artifacts(run):
        remove_path(path)
    for path in previous.iterdir():
        os.replace(path, run / path.name)
    previous.rmdir()


@contextlib.contextmanager
def old_run_kept_until_first_checkpoint(run: Path, replacing: bool):
    """Move an old run's artifacts into ``.previous-run/``; yield ``commit`` (called after each checkpoint), which
    drops them. A failure before the first commit removes the new artifacts and puts the old ones back."""
    previous, committed = run / PREVIOUS, not replacing
    if replacing:
        previous.mkdir()
        for path in run_artifacts(run):
            os.replace(path, previous / path.name)

    def commit() -> None:
        nonlocal committed
        if not committed:
            shutil.rmtree(previous, ignore_errors=True)
            committed = True

    try:
        yield commit
    except BaseException:
        if not committed:
            restore_previous(run)
        raise


def half_run(run: Path) -> bool:
    """A folder a vidnerf run created but whose training never saved a checkpoint (killed before it)."""
    return owned(run) and not (run / CHECKPOINT).exists() and not (run / PREVIOUS).exists()


def _log_lines(run: Path) -> list[tuple[str, dict | None]]:
    """Each line of the log and its record (None for a line cut short by a kill)."""
    path = Path(run) / LOG
    if not path.exists():
        return []
    lines = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            record = json.loads(line)
            lines.append((line, record if isinstance(record, dict) and "step" in record else None))
        except json.JSONDecodeError:
            lines.append((line, None))
    return lines


def read_log(run: Path) -> list[dict]:
    """The log's records in order, without a last line a kill cut short."""
    return [record for _, record in _log_lines(run) if record is not None]


def truncate_log(run: Path, step: int) -> None:
    """Drop log lines past the checkpoint's step: they are trained again, and logged again, after a resume."""
    lines = _log_lines(run)
    kept = [line for line, record in lines if record is not None and record["step"] <= step]
    if len(kept) != len(lines):
        atomic_write_bytes(Path(run) / LOG, "".join(kept).encode())


def kept_message(run: Path, step: int) -> str:
    if step > 0 and (run / CHECKPOINT).exists():
        return f"checkpoint of step {step} kept: continue with vidnerf train --out {run} --resume"
    return "no checkpoint had been saved, so nothing of this run is kept"


# With --resume: these extend the run (recorded in config.json); these say how to run, not what: free to change.
EXTENDING = frozenset({"steps", "max_minutes"})
HOW_TO_RUN = frozenset({"device", "checkpoint_every", "checkpoint_minutes", "log_every"})


def resume_config(saved, requested, given: set[str]) -> tuple:
    """The run's own train config (``saved``, a dataclass) with the ``given`` extensions and run-time settings of
    ``requested``; InputError listing every given flag that contradicts the run's config.json. Returns the config
    and what changed."""
    def same(name: str) -> bool:
        ours, theirs = getattr(requested, name), getattr(saved, name)
        if name == "data":
            return Path(ours).expanduser().resolve() == Path(theirs).expanduser().resolve()
        return ours == theirs

    conflicts = [f"--{name.replace('_', '-')} {getattr(requested, name)} (the run has {getattr(saved, name)})"
                 for name in sorted(given - EXTENDING - HOW_TO_RUN) if not same(name)]
    if conflicts:
        raise InputError(f"--resume continues the run as its config.json says, but {'; '.join(conflicts)}: drop "
                         f"these flags, or train a new run into another --out")
    changed = {name: getattr(requested, name) for name in sorted(given & (EXTENDING | HOW_TO_RUN)) if not same(name)}
    return replace(saved, **changed), changed
