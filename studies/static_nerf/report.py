"""``reports/static_nerf/README.md`` from the measured runs: the headline benchmarks of ``bench/static_nerf.py``
(``bench/results/static_*.json`` and their run folders) and the ablation run folders (``OUT/runs/<name>/``).

Tables and figures come from those files only; the analysis is prose written by hand from the tables, kept in
``analysis.md`` beside this file and included verbatim (``--report-only`` rebuilds the README without training).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from geometry.errors import InputError
from pipeline.data.images import composite_over, read_float_rgb, save_montage
from pipeline.io import atomic_write_bytes
from pipeline.plots import plot_curves
from studies.static_nerf.ablations import ABLATIONS, FAST_BASE, NERF_BASE

ANALYSIS = Path(__file__).with_name("analysis.md")
ORBIT_MODEL = "fast"  # whose benchmark orbit the strip shows (the caption names it)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(f"cannot read {path} ({error}); produce it first (see the report's header)") from None


def _log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines() if line.strip()]


def _ablation_rows(out: Path) -> tuple[list[str], dict[str, dict]]:
    results = {}
    for ablation in ABLATIONS:
        run = out / "runs" / ablation.name
        metrics = _read_json(run / "eval" / "test" / "metrics.json")
        log = _log(run)
        if not log:
            raise InputError(f"{run} logged no step; train it for longer than one log interval")
        config = _read_json(run / "config.json")
        seconds = log[-1]["seconds"]
        rays = sum(entry["batch_rays"] for entry in log) * config["train"]["log_every"]  # rays drawn, approx.
        results[ablation.name] = {"ablation": ablation, "metrics": metrics, "steps": log[-1]["step"],
                                  "seconds": seconds, "train_psnr": log[-1]["psnr"], "rays_per_second": rays / seconds,
                                  "log": log, "config": config}
    rows = ["| run | what changes | test PSNR | SSIM | steps | rays/s (approx.) | last train PSNR | render s/img |",
            "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        m = r["metrics"]
        rows.append(f"| `{name}` | {r['ablation'].question} | {m['psnr']:.2f} | {m['ssim']:.3f} | {r['steps']} | "
                    f"{r['rays_per_second']:,.0f} | {r['train_psnr']:.2f} | {m['seconds_per_image']:.2f} |")
    return rows, results


def _benchmarks(root: Path) -> list[dict]:
    found = []
    for path in sorted((root / "bench" / "results").glob("static_*min.json")):
        result = _read_json(path)
        result["file"] = path.relative_to(root).as_posix()
        found.append(result)
    return found


def _benchmark_rows(benchmarks: list[dict]) -> list[str]:
    rows = ["| model (preset) | resolution | training | steps | rays/s | test PSNR (mean) | test PSNR (pooled) | SSIM "
            "| test views | render s/img | peak memory |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for b in benchmarks:
        res = "x".join(str(v) for v in b.get("resolution", ["?"]))
        for snap in b.get("snapshots", []):
            rows.append(f"| `{b['model']}` ({b['preset']}) | {res} | {snap['train_minutes']:g} min (same run) | "
                        f"{snap['steps']} | | {snap['test_psnr']:.2f} | {_pooled(snap)} | {snap['test_ssim']:.3f} | "
                        f"{b['test_images']} (every {b['test_every']}) | | |")
        rows.append(f"| `{b['model']}` ({b['preset']}) | {res} | {b['train_minutes']:g} min | {b['steps']} | "
                    f"{b['train_rays_per_second']:,.0f} | {b['test_psnr']:.2f} | {_pooled(b)} | {b['test_ssim']:.3f} | "
                    f"{b['test_images']} (every {b['test_every']}) | {b['render_seconds_per_image']:.2f} | "
                    f"{b['peak_memory_gb']:.1f} GB |")
    return rows


def _pooled(result: dict) -> str:
    """The PSNR of the MSE pooled over the test views (the published protocol's), or a dash for a record made
    before it was kept."""
    return f"{result['test_psnr_pooled']:.2f}" if "test_psnr_pooled" in result else "–"


def _curves(out: Path, benchmarks: list[dict], results: dict) -> None:
    lines = {f"{b['model']} {b['train_minutes']:g} min": ([c["seconds"] / 60 for c in b["psnr_curve"]],
                                                          [c["psnr"] for c in b["psnr_curve"]]) for b in benchmarks}
    plot_curves(out / "psnr_vs_time_lego400.png", lines, ylabel="training-batch PSNR (dB)", xlabel="minutes",
                title="lego (resolutions in the table), this 2-core CPU")
    lines = {name: ([e["seconds"] / 60 for e in results[name]["log"]], [e["psnr"] for e in results[name]["log"]])
             for name in (NERF_BASE, "nerf-no-hierarchical", "nerf-no-pe", FAST_BASE, "fast-no-occupancy")}
    plot_curves(out / "psnr_vs_time_ablations.png", lines, ylabel="training-batch PSNR (dB)", xlabel="minutes",
                title="ablations (lower resolution)")


def _renders(out: Path, root: Path, benchmarks: list[dict], views: tuple[str, ...] = ("r_0", "r_50", "r_100")) -> bool:
    """Montage: per view, ground truth | each benchmark's RGB | its depth. False if the images are not on disk."""
    rows = []
    for view in views:
        row = []
        for b in benchmarks:
            eval_dir = root / b["run"] / "eval" / "test"
            if not (eval_dir / f"{view}_rgb.png").exists():
                return False
            if not row:
                gt = root / b["data"] / "test" / f"{view}.png"
                if not gt.exists():
                    return False
                row.append(composite_over(read_float_rgb(gt), torch.ones(3)))  # Blender RGBA over white
            row += [read_float_rgb(eval_dir / f"{view}_rgb.png"), read_float_rgb(eval_dir / f"{view}_depth.png")]
        rows.append(row)
    save_montage(out / "renders.jpg", rows, tile=200)
    return True


def _orbit_strip(out: Path, root: Path, benchmarks: list[dict], frames: int = 6) -> bool:
    import imageio.v3 as iio

    for b in benchmarks:
        video = root / b["run"] / "orbit.mp4"
        if b["model"] == ORBIT_MODEL and video.exists():
            all_frames = iio.imread(video)
            pick = np.linspace(0, len(all_frames) - 1, frames + 1)[:-1].round().astype(int)
            strip = [torch.from_numpy(all_frames[i].astype(np.float32) / 255.0) for i in pick]
            save_montage(out / "orbit_strip.jpg", [strip], tile=160)
            return True
    return False


def write_report(out: Path, root: Path | None = None) -> Path:
    out = Path(out)
    root = Path(root) if root else Path(__file__).resolve().parents[2]  # the repository
    rows, results = _ablation_rows(out)
    benchmarks = _benchmarks(root)
    _curves(out, benchmarks, results)
    have_renders = _renders(out, root, benchmarks) or (out / "renders.jpg").exists()
    have_strip = _orbit_strip(out, root, benchmarks) or (out / "orbit_strip.jpg").exists()
    any_ablation = next(iter(results.values()))
    cfg = any_ablation["config"]
    res = "x".join(str(v) for v in cfg["dataset"]["resolution"])
    minutes = {r["ablation"].model: r["config"]["train"]["max_minutes"] for r in results.values()}
    threads = sorted({r["config"].get("threads", 0) for r in results.values()})
    every = any_ablation["metrics"]["every"]
    text = [
        "# Static NeRF on lego: vanilla `nerf` against `fast`, and ablations", "",
        "Generated by `vidnerf study-static --out reports/static_nerf` (add `--report-only` to rebuild it from the "
        "files) from the ablation runs in `runs/` (their `config.json`, `train_log.jsonl`, `eval/test/metrics.json`) "
        "and the benchmark results " + ", ".join(f"`{b['file']}`" for b in benchmarks) + " written by "
        "`bench/static_nerf.py`. All timings are wall-clock on this 2-core CPU without a GPU.", "",
        "## Headline: lego, this CPU", "", *_benchmark_rows(benchmarks), "",
        "![psnr vs time](psnr_vs_time_lego400.png)", "",
        "PSNR curves are the training batches' (random rays of training views), logged every few steps; the table's "
        "test PSNR is on held-out test views, as the mean of each view's PSNR and as one PSNR from the MSE pooled "
        "over them (the protocol of D-NeRF's and TiNeuVox's evaluation code); SSIM with 'same' padding. No "
        "published lego figure is at 400x400: NeRF's 32.54 dB and instant-ngp's 36.39 are at 800x800.", "",
    ]
    if have_renders:
        text += ["Test views r_0, r_50, r_100: ground truth, then for each benchmark its render and its depth "
                 "(turbo colours, near = blue).", "", "![renders](renders.jpg)", ""]
    if have_strip:
        text += ["Frames of `fast`'s 360-degree orbit (`vidnerf render-orbit`; the camera circles the training "
                 "cameras' centre at their mean radius and height):", "", "![orbit](orbit_strip.jpg)", ""]
    text += [
        f"## Ablations ({res}; training budget per run: " + ", ".join(f"`{m}` {v:g} min" for m, v in minutes.items())
        + f"; test PSNR on every {every}-th test view)", "",
        "Each row is one `vidnerf train` run changing one thing against its baseline (`nerf-tiny` or `fast`); "
        "at a fixed wall-clock budget a change that makes steps slower also means fewer steps. Torch threads per "
        f"run: {', '.join(map(str, threads))} (the study ran beside the 60-minute `nerf` benchmark, one core each).",
        "",
        *rows, "", "![ablation curves](psnr_vs_time_ablations.png)", "",
        "## Analysis", "", "Written by hand from the tables above (`studies/static_nerf/analysis.md`).", "",
        ANALYSIS.read_text().strip(), "",
    ]
    atomic_write_bytes(out / "README.md", "\n".join(text).encode())
    return out / "README.md"
