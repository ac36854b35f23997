"""Fit one image with a coordinate MLP (the brief's task 1), under two protocols.

- ``all``: train on every pixel, report PSNR on every pixel (memorisation);
- ``holdout``: Tancik et al. 2020's protocol, train on the pixels with even row and even column (a quarter),
  report PSNR on the other three quarters (generalisation between pixels).

Input coordinates are pixel centres scaled so the longer side spans [-1, 1] (both axes share one scale, so a
frequency means the same along x and y): ``x_n = (x + 0.5 - W / 2) / (max(W, H) / 2)``, likewise for y.
Training is full-batch Adam on the fixed, once-encoded training pixels.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

from geometry import pixel_grid
from geometry.errors import InputError, RunError, require_choice
from models.coordinate import CoordinateMLP
from models.encodings import make_encoding
from models.hardware import PRECISIONS, choose_precision, cpu_record
from models.mlp import count_parameters
from pipeline.data.images import SKIMAGE_PREFIX, load_rgb, save_rgb
from pipeline.io import atomic_write_json
from pipeline.metrics import mse_to_psnr
from pipeline.outputs import check_output, staged_output
from pipeline.plots import plot_curves
from pipeline.progress import progress

PROTOCOLS = ("all", "holdout")


@dataclass(frozen=True)
class ImageFitConfig:
    image: str
    encoding: str = "pe"  # none | pe | gauss
    frequencies: int = 7  # L for pe; 7 is the best held-out L at 512 px (Nyquist limit 8, see the report)
    layers: int = 4  # hidden layers
    width: int = 256
    steps: int = 2000
    lr: float = 1e-3
    size: int = 512  # longer side in pixels after resizing
    protocol: str = "holdout"
    seed: int = 0
    gauss_features: int = 256
    gauss_scale: float = 5.0  # std of B in cycles per unit; 5 on [-1, 1] is Tancik's 10 on [0, 1]
    # bf16: matmuls in bfloat16 autocast, weights and optimiser in fp32; auto: bf16 where the CPU has it natively
    precision: str = "auto"
    eval_every: int = 25

    def validate(self) -> None:
        require_choice("--protocol", self.protocol, PROTOCOLS)
        require_choice("--precision", self.precision, PRECISIONS)
        if self.frequencies < 0:
            raise InputError(f"--frequencies L must be >= 0, got {self.frequencies}")
        if self.encoding == "pe" and self.frequencies == 0:
            raise InputError("--encoding pe needs --frequencies L >= 1 (use --encoding none for raw coordinates)")
        if self.steps < 1 or self.layers < 1 or self.width < 1 or self.eval_every < 1:
            raise InputError("--steps, --layers, --width and eval interval must all be at least 1")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise InputError(f"--lr must be a positive number, got {self.lr}")
        make_encoding(self.encoding, 2, self.frequencies, self.gauss_features, self.gauss_scale)


def pixel_coordinates(height: int, width: int) -> Tensor:
    """``[H, W, 2]`` normalised (x, y) of pixel centres, the longer side spanning [-1, 1]."""
    half = max(height, width) / 2
    centres = pixel_grid(height, width) + 0.5
    return (centres - centres.new_tensor([width / 2, height / 2])) / half


def split_masks(height: int, width: int, protocol: str) -> tuple[Tensor, Tensor]:
    """Boolean ``(train [H, W], test [H, W])``; for ``holdout`` they are disjoint and cover the image."""
    if protocol == "all":
        everything = torch.ones(height, width, dtype=torch.bool)
        return everything, everything
    rows = torch.arange(height)[:, None] % 2 == 0
    cols = torch.arange(width)[None, :] % 2 == 0
    train = rows & cols
    return train, ~train


@dataclass
class FitResult:
    config: ImageFitConfig
    target: Tensor  # [H, W, 3]
    reconstruction: Tensor  # [H, W, 3]
    metrics: dict
    curve: list[dict] = field(default_factory=list)


def _autocast(precision: str):
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


def fit_image(config: ImageFitConfig, show_progress: bool = True) -> FitResult:
    """Fit ``config.image``; the result's config has the precision ``auto`` resolved to (its metrics say why)."""
    config.validate()
    precision, precision_reason = choose_precision(config.precision)
    config = replace(config, precision=precision)
    target = load_rgb(config.image, config.size)
    height, width = target.shape[:2]
    torch.manual_seed(config.seed)
    encoding = make_encoding(config.encoding, 2, config.frequencies, config.gauss_features, config.gauss_scale,
                             config.seed)
    model = CoordinateMLP(encoding, out_dim=3, width=config.width, depth=config.layers)
    train_mask, test_mask = split_masks(height, width, config.protocol)
    with torch.no_grad():
        features = encoding(pixel_coordinates(height, width)).reshape(height * width, -1)  # encoded once
    colors = target.reshape(-1, 3)
    train_idx, test_idx = train_mask.flatten().nonzero()[:, 0], test_mask.flatten().nonzero()[:, 0]
    train_features, train_colors = features[train_idx], colors[train_idx]
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)

    def evaluate() -> tuple[Tensor, float, float]:
        with torch.no_grad(), _autocast(config.precision):
            image = model.from_features(features)
        err = (image - colors) ** 2
        return image, mse_to_psnr(float(err[train_idx].mean())), mse_to_psnr(float(err[test_idx].mean()))

    curve, train_seconds = [], 0.0
    bar = progress(range(1, config.steps + 1), f"fit-image {config.encoding}", enabled=show_progress)
    for step in bar:
        start = time.perf_counter()
        with _autocast(config.precision):
            prediction = model.from_features(train_features)
        loss = torch.mean((prediction - train_colors) ** 2)
        if not torch.isfinite(loss):
            raise RunError(f"loss became {float(loss.detach())} at step {step}; lower --lr (now {config.lr})")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        train_seconds += time.perf_counter() - start
        if step % config.eval_every == 0 or step == config.steps or step == 1:
            _, psnr_train, psnr_test = evaluate()
            curve.append({"step": step, "seconds": round(train_seconds, 3), "psnr_train": psnr_train,
                          "psnr_test": psnr_test})
            bar.set_postfix_str(f"train {psnr_train:.2f} dB, test {psnr_test:.2f} dB")
    reconstruction, psnr_train, psnr_test = evaluate()
    metrics = {
        "psnr_train": psnr_train,
        "psnr_test": psnr_test,
        "test_pixels": "all pixels (same as train)" if config.protocol == "all" else "held-out pixels only",
        "steps": config.steps,
        "seconds": round(train_seconds, 2),
        "params": count_parameters(model),
        "resolution": [width, height],
        "num_train_pixels": int(train_idx.numel()),
        "num_test_pixels": int(test_idx.numel()),
        "protocol": config.protocol,
        "precision": precision,
        "precision_reason": precision_reason,
        "cpu": cpu_record(),
    }
    return FitResult(config, target, reconstruction.reshape(height, width, 3), metrics, curve)


def write_fit(result: FitResult, out: Path, overwrite: bool = False, inputs=()) -> Path:
    """``metrics.json``, ``config.json``, ``curve.json``, ``reconstruction.png``, ``psnr_curve.png`` in ``out``."""
    with staged_output(out, "fit-image", overwrite, inputs) as tmp:
        atomic_write_json(tmp / "config.json", {**asdict(result.config), "precision_reason":
                                                result.metrics["precision_reason"], "cpu": result.metrics["cpu"]})
        atomic_write_json(tmp / "metrics.json", result.metrics)
        atomic_write_json(tmp / "curve.json", result.curve)
        save_rgb(tmp / "reconstruction.png", result.reconstruction)
        steps = [c["step"] for c in result.curve]
        lines = {"train pixels": (steps, [c["psnr_train"] for c in result.curve])}
        if result.config.protocol == "holdout":
            lines["held-out pixels"] = (steps, [c["psnr_test"] for c in result.curve])
        c = result.config
        plot_curves(tmp / "psnr_curve.png", lines, title=f"{c.encoding} L={c.frequencies} {c.layers}x{c.width}")
    return Path(out)


def run_fit_image(config: ImageFitConfig, out: Path, overwrite: bool = False, show_progress: bool = True) -> str:
    config.validate()
    inputs = [] if config.image.startswith(SKIMAGE_PREFIX) else [config.image]
    check_output(out, overwrite, inputs)
    result = fit_image(config, show_progress)
    write_fit(result, out, overwrite, inputs)
    m = result.metrics
    return (f"{out}: PSNR train {m['psnr_train']:.2f} dB, test {m['psnr_test']:.2f} dB ({m['test_pixels']}), "
            f"{m['steps']} steps in {m['seconds']:.1f} s, {m['params']} parameters")
