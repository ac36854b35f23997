"""``vidnerf study-static``: the static NeRF study of the brief's task 2, and ``reports/static_nerf/README.md``.

Two kinds of measured runs feed the report:
- the headline benchmarks of ``bench/static_nerf.py`` (``fast`` and ``nerf`` on lego at 400x400, all or every
  K-th test view), read from ``bench/results/static_*.json`` and their run folders;
- the ablations below: each a normal ``vidnerf train`` run folder under ``OUT/runs/<name>/`` trained for the same
  wall-clock budget at a lower resolution, reused when it already exists with the same config (an interrupted
  study resumes), then evaluated on the test split.
The README is generated from those files only (``--report-only`` rebuilds it without training).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from geometry.errors import InputError
from pipeline.evaluate import evaluate
from pipeline.datasets import composite_over
from pipeline.image_fit import plot_curves
from pipeline.images import read_float_rgb, save_montage
from pipeline.io import atomic_write_bytes
from pipeline.train import TrainConfig, train


@dataclass(frozen=True)
class Ablation:
    name: str
    model: str
    question: str
    preset: str | None = None
    model_overrides: dict = field(default_factory=dict)
    train_overrides: dict = field(default_factory=dict)


NERF_BASE = "nerf-tiny"
FAST_BASE = "fast"
# The ablations run at a quarter of lego's resolution (100x100) on one core. `nerf` ablates around its `tiny`
# preset with 512-ray batches: `small` manages only about 100 steps of 1,024 rays in 5 minutes on one core,
# too early in training for any comparison to mean something. fast's finest plane is scaled with the
# resolution (128 cells, about a pixel's footprint) so its baseline is the model as it should be set up there.
NERF_BATCH = {"batch_rays": 512}
FAST_PLANES = {"resolutions": (16, 32, 64, 128)}
ABLATIONS = (
    Ablation(NERF_BASE, "nerf", "baseline: 4x64, skip at 2, PE L = 10 / 4, 32 coarse + 32 fine samples", "tiny",
             {}, NERF_BATCH),
    Ablation("nerf-no-pe", "nerf", "positional encoding off (raw x, d)", "tiny",
             {"position_frequencies": 0, "direction_frequencies": 0}, NERF_BATCH),
    Ablation("nerf-L5", "nerf", "PE with L = 5 on positions", "tiny", {"position_frequencies": 5}, NERF_BATCH),
    # ReLU density (the paper's) can die at the start (zero density everywhere has zero gradient); the same
    # encoding comparison with softplus density, which cannot:
    Ablation("nerf-tiny-softplus", "nerf", "baseline with softplus density", "tiny",
             {"density_activation": "softplus"}, NERF_BATCH),
    Ablation("nerf-no-pe-softplus", "nerf", "softplus density, positional encoding off", "tiny",
             {"density_activation": "softplus", "position_frequencies": 0, "direction_frequencies": 0}, NERF_BATCH),
    Ablation("nerf-L5-softplus", "nerf", "softplus density, PE with L = 5", "tiny",
             {"density_activation": "softplus", "position_frequencies": 5}, NERF_BATCH),
    Ablation("nerf-no-hierarchical", "nerf", "one pass of 64 stratified samples (same count, no fine pass)",
             "tiny", {"num_coarse": 64, "num_fine": 0}, NERF_BATCH),
    Ablation("nerf-half-samples", "nerf", "half the samples: 16 coarse + 16 fine", "tiny",
             {"num_coarse": 16, "num_fine": 16}, NERF_BATCH),
    Ablation("nerf-6x128", "nerf", "wider and deeper: 6x128, skip at 3", "tiny", {"width": 128, "depth": 6, "skip": 3},
             NERF_BATCH),
    Ablation("nerf-constant-lr", "nerf", "constant learning rate (no decay)", "tiny", {},
             {**NERF_BATCH, "lr": 1e-3, "lr_final": 1e-3}),
    Ablation(FAST_BASE, "fast", "baseline: tri-planes (16-128) + occupancy grid + early ray termination", "default",
             FAST_PLANES),
    Ablation("fast-no-occupancy", "fast", "occupancy grid off (every cell sampled)", "default",
             {**FAST_PLANES, "occupancy": False}),
    Ablation("fast-no-early-stop", "fast", "early ray termination off", "default", {**FAST_PLANES, "early_stop": 0.0}),
    Ablation("fast-constant-lr", "fast", "constant learning rate (no decay)", "default", FAST_PLANES,
             {"lr": 2e-2, "lr_final": 2e-2}),
)


def _config(ablation: Ablation, data: Path, minutes: dict[str, float], downscale: int) -> TrainConfig:
    return TrainConfig(data=str(data), model=ablation.model, preset=ablation.preset, steps=10**7,
                       max_minutes=minutes[ablation.model],
                       downscale=downscale, seed=0, model_overrides=dict(ablation.model_overrides),
                       **ablation.train_overrides).with_preset_defaults()


def _existing(run: Path, config: TrainConfig) -> bool:
    """The run was trained with this config (a setting its config.json lacks, added since, counts as the same)
    and evaluated."""
    try:
        saved = json.loads((run / "config.json").read_text())["train"]
        wanted = json.loads(json.dumps({k: v for k, v in asdict(config).items() if k != "model_saved"}))
        return all(saved.get(k, v) == v for k, v in wanted.items()) and (run / "eval" / "test" / "metrics.json").exists()
    except (OSError, json.JSONDecodeError, KeyError, AttributeError):
        return False


def run_study(data: Path, out: Path, minutes: dict[str, float], downscale: int, every: int,
              only: list[str] | None = None, show_progress: bool = True) -> str:
    """``minutes``: training budget per model name (``{"nerf": 5, "fast": 2}``)."""
    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    if downscale < 1:
        raise InputError(f"--downscale must be a whole number >= 1, got {downscale}")
    bad = {k: v for k, v in minutes.items() if not v > 0}
    if bad:
        raise InputError(f"training budgets must be positive minutes, got {bad}")
    names = {a.name for a in ABLATIONS}
    unknown = set(only or ()) - names
    if unknown:
        raise InputError(f"unknown ablation(s) {sorted(unknown)}; choose from {sorted(names)}")
    for ablation in ABLATIONS:
        if only and ablation.name not in only:
            continue
        run = Path(out) / "runs" / ablation.name
        config = _config(ablation, data, minutes, downscale)
        if _existing(run, config):
            continue
        train(config, run, overwrite=True, show_progress=show_progress)
        evaluate(run, "test", every=every, show_progress=show_progress)
    missing = [a.name for a in ABLATIONS if not (Path(out) / "runs" / a.name / "eval" / "test" / "metrics.json").exists()]
    if missing:  # --only trained a subset: the report compares them all, so it waits for the rest
        return (f"trained {', '.join(only or [])} into {Path(out) / 'runs'}; the report needs every ablation, "
                f"still missing: {', '.join(missing)} (run study-static without --only to train them)")
    return f"wrote {write_report(Path(out))}"


# ------------------------------------------------------------------------------------------------- report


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


def _delta(results: dict, name: str, base: str) -> float:
    return results[name]["metrics"]["psnr"] - results[base]["metrics"]["psnr"]


def _stuck(results: dict, name: str) -> bool:
    """The run's training PSNR never rose 2 dB above where it started."""
    psnrs = [entry["psnr"] for entry in results[name]["log"]]
    return max(psnrs) - psnrs[0] < 2.0


def _psnr_range(results: dict, name: str) -> str:
    psnrs = [entry["psnr"] for entry in results[name]["log"]]
    return f"{min(psnrs):.1f} to {max(psnrs):.1f} dB over {results[name]['steps']} steps"


def _encoding_line(results: dict, suffix: str, label: str) -> str:
    base, none, low = f"{NERF_BASE}{suffix}", f"nerf-no-pe{suffix}", f"nerf-L5{suffix}"
    p = {name: results[name]["metrics"]["psnr"] for name in (base, none, low)}

    def verdict(name: str) -> str:
        if _stuck(results, name):
            return (f"never left its initial state (training PSNR {_psnr_range(results, name)}: the density died, "
                    "zero everywhere, and the render is the empty white background)")
        return f"reaches {p[name]:.2f} dB ({p[name] - p[base]:+.2f})"

    line = (f"- **Positional encoding ({label}).** Baseline L = 10: {p[base]:.2f} dB"
            + (" (itself stuck)" if _stuck(results, base) else "") + f". Without encoding the model "
            f"{verdict(none)}; with L = 5 it {verdict(low)}.")
    if not _stuck(results, none) and not _stuck(results, base) and p[none] < p[base]:
        line += (" Raw coordinates cannot express the texture and edges (spectral bias, as in the image-fitting "
                 "study).")
    if not _stuck(results, low) and not _stuck(results, base):
        line += (" The lower band is enough at 100x100 and this budget." if p[low] >= p[base] else
                 " The full L = 10 band pays off even at this budget.")
    return line


def _minutes(results: dict, name: str) -> float:
    return results[name]["config"]["train"]["max_minutes"]


def _schedule_line(results: dict) -> str:
    nerf, fast = _delta(results, "nerf-constant-lr", NERF_BASE), _delta(results, "fast-constant-lr", FAST_BASE)
    line = (f"- **Learning-rate schedule.** A constant rate instead of the decay to a tenth over the budget: "
            f"{results['nerf-constant-lr']['metrics']['psnr']:.2f} dB for `nerf` ({nerf:+.2f}) and "
            f"{results['fast-constant-lr']['metrics']['psnr']:.2f} dB for `fast` ({fast:+.2f}). ")
    if nerf > 0 and fast > 0:
        return line + ("At budgets this short the decay lowers the rate before either model has converged, so "
                       "the constant rate wins; decay pays when a run is long enough to reach its plateau.")
    if nerf < 0 and fast < 0:
        return line + "The decay helps both: the late, small steps refine what the large ones found."
    return line + "The schedule matters differently for the two models at this budget."


def _fast_line(results: dict) -> str:
    def rays(name: str) -> str:
        return f"{results[name]['rays_per_second']:,.0f}"

    base, grid, stop = (results[n]["metrics"] for n in (FAST_BASE, "fast-no-occupancy", "fast-no-early-stop"))
    d_grid, d_stop = _delta(results, "fast-no-occupancy", FAST_BASE), _delta(results, "fast-no-early-stop", FAST_BASE)
    line = (f"- **Occupancy grid (`fast`).** Without it every cell is sampled: {rays('fast-no-occupancy')} training "
            f"rays/s instead of {rays(FAST_BASE)} (batches shrink to keep the per-step sample budget), "
            f"{grid['psnr']:.2f} dB ({d_grid:+.2f}), and {grid['seconds_per_image']:.2f} s to render a view against "
            f"{base['seconds_per_image']:.2f} s. **Early ray termination:** without it {rays('fast-no-early-stop')} "
            f"rays/s, {stop['psnr']:.2f} dB ({d_stop:+.2f}), {stop['seconds_per_image']:.2f} s per view; ")
    if d_stop >= 0:
        line += ("at this resolution and this early in training the density-only pass costs more than it saves: "
                 "the field is still soft, so few samples lie behind an opaque point. It stays on by default because "
                 "it bounds the work once a solid scene's density is sharp; whether it pays in the 10-minute 400x400 "
                 "benchmark was not measured.")
    else:
        line += "skipping the samples behind opaque points pays for its extra density pass."
    return line


def _ablation_analysis(results: dict) -> list[str]:
    d = lambda name, base=NERF_BASE: _delta(results, name, base)  # noqa: E731
    p = lambda name: results[name]["metrics"]["psnr"]  # noqa: E731
    steps = lambda name: results[name]["steps"]  # noqa: E731
    lines = [
        _encoding_line(results, "", "ReLU density, the paper's"),
        _encoding_line(results, "-softplus", "softplus density"),
        f"- **Hierarchical sampling.** One pass of 64 stratified samples scores {p('nerf-no-hierarchical'):.2f} dB "
        f"({d('nerf-no-hierarchical'):+.2f} dB against coarse + fine with the same sample count); "
        + ("the fine pass concentrates samples at the surface, which a single uniform pass cannot."
           if d('nerf-no-hierarchical') < 0 else
           "at this budget the single network trains more steps per second "
           f"({steps('nerf-no-hierarchical')} against {steps(NERF_BASE)}), which outweighs better-placed samples."),
        f"- **Samples per ray.** Halving them (16 + 16) gives {p('nerf-half-samples'):.2f} dB "
        f"({d('nerf-half-samples'):+.2f} dB) with {steps('nerf-half-samples')} steps instead of {steps(NERF_BASE)}: "
        + ("under a fixed wall-clock budget more, coarser steps win."
           if d('nerf-half-samples') > 0 else "the coarser sampling costs more than the extra steps give."),
        f"- **Width and depth.** 6x128 reaches {p('nerf-6x128'):.2f} dB ({d('nerf-6x128'):+.2f} against 4x64) in "
        f"{steps('nerf-6x128')} steps against {steps(NERF_BASE)}: on a CPU budget the network's cost per step "
        "decides as much as its capacity. (The paper's 8x256 was not run: at this budget it manages too few steps "
        "to say anything.)",
        _schedule_line(results),
        _fast_line(results),
        f"- **`fast` against `nerf`:** `fast` after {_minutes(results, FAST_BASE):g} minutes scores {p(FAST_BASE):.2f} "
        f"dB, `nerf` after {_minutes(results, NERF_BASE):g} minutes {p(NERF_BASE):.2f} dB "
        f"({_delta(results, FAST_BASE, NERF_BASE):+.2f} dB for `fast` in less time); `fast` renders a view in "
        f"{results[FAST_BASE]['metrics']['seconds_per_image']:.2f} s against "
        f"{results[NERF_BASE]['metrics']['seconds_per_image']:.2f} s.",
    ]
    return lines


def _benchmarks(root: Path) -> list[dict]:
    found = []
    for path in sorted((root / "bench" / "results").glob("static_*min.json")):
        result = _read_json(path)
        result["file"] = path.relative_to(root).as_posix()
        found.append(result)
    return found


def _benchmark_rows(benchmarks: list[dict]) -> list[str]:
    rows = ["| model (preset) | resolution | training | steps | rays/s | test PSNR | SSIM | test views | render s/img "
            "| peak memory |", "|---|---|---|---|---|---|---|---|---|---|"]
    for b in benchmarks:
        res = "x".join(str(v) for v in b.get("resolution", ["?"]))
        for snap in b.get("snapshots", []):
            rows.append(f"| `{b['model']}` ({b['preset']}) | {res} | {snap['train_minutes']:g} min (same run) | "
                        f"{snap['steps']} | | {snap['test_psnr']:.2f} | {snap['test_ssim']:.3f} | "
                        f"{b['test_images']} (every {b['test_every']}) | | |")
        rows.append(f"| `{b['model']}` ({b['preset']}) | {res} | {b['train_minutes']:g} min | {b['steps']} | "
                    f"{b['train_rays_per_second']:,.0f} | {b['test_psnr']:.2f} | {b['test_ssim']:.3f} | "
                    f"{b['test_images']} (every {b['test_every']}) | {b['render_seconds_per_image']:.2f} | "
                    f"{b['peak_memory_gb']:.1f} GB |")
    return rows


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
        if b["model"] == "fast" and video.exists():
            all_frames = iio.imread(video)
            pick = np.linspace(0, len(all_frames) - 1, frames + 1)[:-1].round().astype(int)
            strip = [torch.from_numpy(all_frames[i].astype(np.float32) / 255.0) for i in pick]
            save_montage(out / "orbit_strip.jpg", [strip], tile=160)
            return True
    return False


def write_report(out: Path, root: Path | None = None) -> Path:
    out = Path(out)
    root = Path(root) if root else Path(__file__).resolve().parents[1]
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
    fast_b = [b for b in benchmarks if b["model"] == "fast"]
    nerf_b = [b for b in benchmarks if b["model"] == "nerf"]
    headline = []
    if fast_b:
        f = fast_b[0]
        headline.append(
            f"- `fast` after {f['train_minutes']:g} minutes: **{f['test_psnr']:.2f} dB** test PSNR (SSIM "
            f"{f['test_ssim']:.3f}) on {f['test_images']} test views, {f['train_rays_per_second']:,.0f} training rays/s "
            f"(nerfstudio's nerfacto: about 470 rays/s on this CPU), {f['render_seconds_per_image']:.2f} s to render a "
            f"view, {f['peak_memory_gb']:.1f} GB peak memory. The brief's bar is 28 dB (goal 30+): "
            + ("met." if f["test_psnr"] >= 28 else f"**not met**, {28 - f['test_psnr']:.1f} dB short."))
    for n in nerf_b:
        nerf_res = "x".join(str(v) for v in n["resolution"])
        early = "".join(f"{s['test_psnr']:.2f} dB after {s['train_minutes']:g} minutes and " for s in n["snapshots"])
        headline.append(f"- `nerf` ({n['preset']}, {nerf_res}, {n['threads']} thread(s)): {early}{n['test_psnr']:.2f} dB "
                        f"after {n['train_minutes']:g} (every {n['test_every']}-th test view), "
                        f"{n['train_rays_per_second']:,.0f} rays/s.")
        if fast_b:
            f = fast_b[0]
            headline.append(f"- `fast` trains {f['train_rays_per_second'] / n['train_rays_per_second']:.0f}x more rays per second "
                            f"({f['threads']} threads against {n['threads']}), and after {f['train_minutes']:g} minutes it is "
                            f"{f['test_psnr'] - n['test_psnr']:+.1f} dB against `nerf`'s {n['train_minutes']:g}-minute "
                            "result (at a lower resolution for `nerf`, which makes its task easier).")
    text = [
        "# Static NeRF on lego: vanilla `nerf` against `fast`, and ablations", "",
        "Generated by `vidnerf study-static --out reports/static_nerf` (add `--report-only` to rebuild it from the "
        "files) from the ablation runs in `runs/` (their `config.json`, `train_log.jsonl`, `eval/test/metrics.json`) "
        "and the benchmark results " + ", ".join(f"`{b['file']}`" for b in benchmarks) + " written by "
        "`bench/static_nerf.py`. All timings are wall-clock on this 2-core CPU without a GPU.", "",
        "## Headline: lego, this CPU", "", *headline, "", *_benchmark_rows(benchmarks), "",
        "![psnr vs time](psnr_vs_time_lego400.png)", "",
        "PSNR curves are the training batches' (random rays of training views), logged every few steps; the table's "
        "test PSNR is on held-out test views.", "",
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
        "## Analysis", "", *_ablation_analysis(results), "",
    ]
    atomic_write_bytes(out / "README.md", "\n".join(text).encode())
    return out / "README.md"
