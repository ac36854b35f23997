"""``vidnerf ablate-image``: the encoding / depth / width study of the brief's task 1 (the fits; the report is
:mod:`studies.image_fit.report`).

Every configuration is fitted under both protocols (``all`` = memorisation, ``holdout`` = Tancik's
generalisation between pixels) on each image; each fit is a normal ``fit-image`` run folder under
``OUT/runs/<image>/<name>-<protocol>/``, reused when it already exists with the same config (so an
interrupted study resumes).
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

from geometry.errors import InputError
from models.hardware import choose_precision
from pipeline.data.images import load_rgb
from pipeline.image_fit import PROTOCOLS, ImageFitConfig, fit_image, write_fit
from studies.image_fit.report import write_report
from studies.image_fit.variants import image_slug, study_variants


def _existing(run_dir: Path, config: ImageFitConfig) -> bool:
    """Whether ``run_dir`` holds a finished fit of ``config`` (its precision as ``auto`` resolves on this machine;
    the record of why and of the CPU aside)."""
    resolved = asdict(replace(config, precision=choose_precision(config.precision)[0]))
    try:
        saved = json.loads((run_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return {k: v for k, v in saved.items() if k in resolved} == resolved and (run_dir / "metrics.json").exists()


def run_study(images: list[str], out: Path, size: int, steps: int, precision: str = "auto",
              show_progress: bool = True) -> Path:
    if len(images) < 1:
        raise InputError("ablate-image needs at least one image")
    if size < 2 or steps < 1:
        raise InputError(f"--size must be at least 2 and --steps at least 1, got {size} and {steps}")
    for spec in images:
        load_rgb(spec, 8)  # fail on a bad image before hours of fitting, not after
    out = Path(out)
    for spec in images:
        for variant in study_variants():
            for protocol in PROTOCOLS:
                base = ImageFitConfig(image=spec, size=size, steps=steps, precision=precision, protocol=protocol)
                config = replace(base, **variant.overrides)
                run_dir = out / "runs" / image_slug(spec) / f"{variant.name}-{protocol}"
                if _existing(run_dir, config):
                    continue
                write_fit(fit_image(config, show_progress), run_dir, overwrite=True)
    return write_report(images, out)
