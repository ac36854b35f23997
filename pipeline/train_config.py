"""The settings of a training run (:class:`TrainConfig`), as ``config.json`` records them, and the pure functions
of them that the training loop and evaluation share: the learning-rate schedule, the device, the per-process share
of the batch."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from geometry.errors import InputError
from models.registry import ModelConfig
from pipeline.data.datasets import Dataset, load_dataset
from pipeline.distributed import split
from pipeline.outputs import vidnerf_version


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
    # with random_background, images without alpha too: a real capture's pixel is the scene's, never the
    # background's, so a field that lets the background through is wrong by a random colour and learns to be
    # opaque (with the fixed background, cat.mp4's fastdyn renders a median pixel 0.48 opaque, a haze over white
    # that no ray stops in). None: the preset's (off where a preset does not name it)
    opaque_random_background: bool | None = None
    holdout_times: int = 0  # > 0: every such training frame (in time order) is held out, see hold_out_times
    holdout_ends: bool = False  # the first and last training frames held out too (times beyond the trained ones)
    target_samples: int | None = None  # occupancy models: rays per batch adapt to this many samples; preset's
    # this share of each batch is drawn where the model is still wrong (pipeline.data.error_map), the rest
    # uniformly; None: the preset's (off where a preset does not name it)
    error_sampling: float | None = None
    # dynamic data: each training ray's time moved by up to this share of the clip (pipeline.data.datasets
    # .jitter_times), shrinking linearly to none at time_jitter_until of training (1: over the whole run; None:
    # constant); None: the preset's (off where a preset does not name it)
    time_jitter: float | None = None
    time_jitter_until: float | None = None
    log_every: int = 25
    checkpoint_every: int = 500
    checkpoint_minutes: float = 2.0  # also a checkpoint after this much training time since the last one
    schedule_minutes: float | None = None  # the lr decays over this many minutes (None: --max-minutes or steps)
    # a trained run's resolved model settings (read_run_config fills it from config.json; ModelConfig.saved)
    model_saved: dict | None = None

    def with_preset_defaults(self) -> "TrainConfig":
        """The same config with every ``None`` filled from the model preset (what config.json records)."""
        values = self.model_config.resolved()
        keys = ("batch_rays", "lr", "lr_final", "target_samples", "random_background", "opaque_random_background",
                "error_sampling", "time_jitter", "time_jitter_until")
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
        if not 0 <= (self.error_sampling or 0.0) < 1:
            raise InputError(f"--error-sampling is the share of a batch drawn by error, in [0, 1); got "
                             f"{self.error_sampling}")
        if not 0 <= (self.time_jitter or 0.0) <= 1:
            raise InputError(f"time_jitter is a share of the clip in [0, 1], got {self.time_jitter}")
        if self.time_jitter_until is not None and not 0 < self.time_jitter_until <= 1:
            raise InputError(f"time_jitter_until is a share of training in (0, 1] (or unset: constant), got "
                             f"{self.time_jitter_until}")
        if self.holdout_times < 0:
            raise InputError(f"--holdout-times must be 0 (off) or at least 2, got {self.holdout_times}")
        self.model_config.resolved()
        split(self.batch_rays, world, "--batch-rays")  # each process its equal share

    @property
    def model_config(self) -> ModelConfig:
        return ModelConfig(self.model, self.preset, dict(self.model_overrides), self.model_saved)


def run_dataset(config: TrainConfig) -> Dataset:
    """The dataset a run trains on, as its config names it (downscale, background, held-out times)."""
    return load_dataset(Path(config.data), config.downscale, config.background, config.holdout_times,
                        config.holdout_ends)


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


def time_jitter(config: TrainConfig, progress: float) -> float:
    """How far a training ray's time may move at ``progress``: ``time_jitter``, shrinking linearly to 0 at
    ``time_jitter_until`` of training when that is set."""
    amount = config.time_jitter or 0.0
    if config.time_jitter_until is None:
        return amount
    return amount * max(0.0, 1.0 - progress / config.time_jitter_until)


def learning_rate(config: TrainConfig, progress: float) -> float:
    """Exponential decay from ``lr`` to ``lr_final`` over training (``progress`` in [0, 1])."""
    return config.lr * (config.lr_final / config.lr) ** progress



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


def recorded_settings(config: TrainConfig) -> dict:
    """What config.json's ``train`` holds of a config (``model_saved`` is its ``model.resolved``)."""
    return {k: v for k, v in asdict(config).items() if k != "model_saved"}
