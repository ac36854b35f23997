"""The dynamic report's figures, rebuilt from the run folders when they are on disk and kept otherwise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from pipeline.data.images import composite_over, read_float_rgb, save_montage
from pipeline.io import atomic_write_json
from pipeline.plots import plot_curves
from studies.dynamic.records import NEW_MODEL, SCENES, pick


def psnr_over_time_figure(out: Path, results: list[dict]) -> bool:
    lines = {}
    for r in results:
        if r["model"] == NEW_MODEL and not r.get("tag") and all("time" in e for e in r["per_image"]):
            timed = sorted((e["time"], e["psnr"]) for e in r["per_image"])
            lines[r["scene"]] = ([t for t, _ in timed], [p for _, p in timed])
    if not lines:
        return False
    plot_curves(out / "psnr_vs_time.png", lines, xlabel="time", title=f"`{NEW_MODEL}`: PSNR of each evaluation view")
    return True


def renders_figure(out: Path, root: Path, results: list[dict], per_scene: int = 3) -> bool:
    """Per scene: ground truth and ``fastdyn``'s render at ``per_scene`` evaluation times (early, middle, late).

    Built only from evaluations whose PSNR is the result file's (a run folder left by an older benchmark run
    does not count). ``renders.json`` beside it records which results it shows, so a report regenerated without
    the run folders (a fresh clone) keeps the figure only while those results stand: see :func:`current_renders`.
    """
    rows, shown = [], {}
    for scene in SCENES:
        record = pick(results, NEW_MODEL, scene)
        if record is None:
            continue
        eval_dir = root / record["run"] / "eval" / record["split"]
        metrics = eval_dir / "metrics.json"
        if not metrics.exists() or abs(json.loads(metrics.read_text())["psnr"] - record["psnr"]) > 1e-9:
            return False
        data = root / ".." / "shared" / "data" / "dnerf" / scene / record["split"]
        timed = sorted(record["per_image"], key=lambda e: e.get("time", 0.0))
        chosen = [timed[i] for i in np.linspace(0, len(timed) - 1, per_scene).round().astype(int)]
        row = []
        for entry in chosen:
            render, truth = eval_dir / f"{entry['name']}_rgb.png", data / f"{entry['name']}.png"
            if not (render.exists() and truth.exists()):
                return False
            row += [composite_over(read_float_rgb(truth), torch.ones(3)), read_float_rgb(render)]
        rows.append(row)
        shown[scene] = record["psnr"]
    if not rows:
        return False
    save_montage(out / "renders.jpg", rows, tile=128)
    atomic_write_json(out / "renders.json", shown)
    return True


def current_renders(out: Path, results: list[dict]) -> bool:
    """Whether ``renders.jpg`` shows the current ``fastdyn`` results; a stale figure (and its record) is removed."""
    figure, record = out / "renders.jpg", out / "renders.json"
    if not figure.exists():
        return False
    shown = json.loads(record.read_text()) if record.exists() else {}
    current = {s: r["psnr"] for s in SCENES if (r := pick(results, NEW_MODEL, s))}
    if shown and shown == current:
        return True
    figure.unlink()
    record.unlink(missing_ok=True)
    return False


def video_strip(out: Path, name: str, video: Path, frames: int = 6) -> bool:
    import imageio.v3 as iio

    if not video.exists():
        return False
    all_frames = iio.imread(video)
    pick = np.linspace(0, len(all_frames) - 1, frames).round().astype(int)
    save_montage(out / name, [[torch.from_numpy(all_frames[i].astype(np.float32) / 255.0) for i in pick]], tile=140)
    return True
