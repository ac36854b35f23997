"""``vidnerf report-dynamic``: ``reports/dynamic/README.md`` from the measured dynamic runs.

Inputs, all written by the benchmarks (nothing here trains):
- ``bench/results/dynamic/<model>_<scene>[_<tag>].json`` from ``bench/dynamic.py``: the D-NeRF scenes (no tag:
  the headline runs; ``interp``: time-interpolation runs; ``abl-*``: the new model's ablations);
- ``bench/results/dynamic_video.json`` from ``bench/dynamic_video.py`` (the real monocular video).
Figures (renders beside ground truth at several times, orbits, PSNR over time) are rebuilt from the run folders
when they are on disk and kept otherwise, so the README can be regenerated from a fresh clone.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from geometry.errors import InputError
from models.presets import PRESETS
from pipeline.datasets import composite_over
from pipeline.image_fit import plot_curves
from pipeline.images import read_float_rgb, save_montage
from pipeline.io import atomic_write_bytes, atomic_write_json

SCENES = ("bouncingballs", "hellwarrior", "hook", "jumpingjacks", "lego", "standup")
# Pumarola et al. 2021, Table 1 (400x400): T-NeRF and D-NeRF PSNR / SSIM
PUBLISHED = {"bouncingballs": (37.81, 38.93), "hellwarrior": (23.19, 25.02), "hook": (27.21, 29.25),
             "jumpingjacks": (32.01, 32.80), "lego": (23.82, 21.64), "standup": (31.24, 32.79)}
MODELS = ("fastdyn", "fastdef", "tnerf", "dnerf")
EVAL_SPLIT = {"lego": "val"}  # the community scores D-NeRF lego on val (bench/dynamic.py uses this too)
NEW_MODEL = "fastdyn"
# The preset's earlier headline runs, kept under these tags when the headline moved on, newest first: `ch8`, the
# fused kernel's runs with 8 channels a plane; `grid-sample`, those from before the fused kernel.
HEADLINE_COPIES = ("ch8", "grid-sample")
KERNEL_BASE_TAG = "grid-sample"
TARGET, GOAL = 29.0, 30.5


def load_results(root: Path) -> list[dict]:
    results = []
    for path in sorted((root / "bench" / "results" / "dynamic").glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise InputError(f"cannot read {path} ({error}); rerun the benchmark that wrote it") from None
        record["file"] = path.relative_to(root).as_posix()
        results.append(record)
    return results


def _pick(results: list[dict], model: str, scene: str, tag: str = "") -> dict | None:
    return next((r for r in results if r["model"] == model and r["scene"] == scene and r.get("tag", "") == tag), None)


def _cell(record: dict | None) -> str:
    return f"{record['psnr']:.2f} / {record['ssim']:.3f}" if record else "-"


def headline_rows(results: list[dict]) -> tuple[list[str], dict[str, float]]:
    """Per-scene PSNR / SSIM of each model beside the published numbers; the averages over the six scenes."""
    models = [m for m in MODELS if any(_pick(results, m, s) for s in SCENES)]
    rows = ["| scene (split) | " + " | ".join(f"`{m}` PSNR / SSIM" for m in models)
            + " | published T-NeRF / D-NeRF PSNR |", "|---" * (len(models) + 2) + "|"]
    averages = {}
    for scene in SCENES:
        picks = [_pick(results, m, scene) for m in models]
        split = next((p["split"] for p in picks if p), EVAL_SPLIT.get(scene, "test"))
        rows.append(f"| {scene} ({split}) | " + " | ".join(_cell(p) for p in picks)
                    + f" | {PUBLISHED[scene][0]:.2f} / {PUBLISHED[scene][1]:.2f} |")
    for model in models:
        done = [_pick(results, model, s) for s in SCENES]
        if all(done):
            averages[model] = float(np.mean([d["psnr"] for d in done]))
    pub = [float(np.mean([PUBLISHED[s][i] for s in SCENES])) for i in (0, 1)]
    rows.append("| **average of the six** | " + " | ".join(
        f"**{averages[m]:.2f}**" if m in averages else "(not all scenes)" for m in models)
        + f" | {pub[0]:.2f} / {pub[1]:.2f} |")
    return rows, averages


def subset_note(results: list[dict]) -> list[str]:
    """Which models' headline cells average only every k-th evaluation view (``--every``)."""
    strided = sorted({(r["model"], r["every"]) for r in results
                      if not r.get("tag") and r.get("every", 1) > 1 and r["scene"] in SCENES})
    if not strided:
        return []
    return ["Cells of " + ", ".join(f"`{m}` (every {k}th view)" for m, k in strided) + " average only those views; "
            "the comparisons above are made on the views both models were scored on.", ""]


def speed_rows(results: list[dict]) -> list[str]:
    rows = ["| model (preset) | scene | training | steps | rays/s | threads | render s / frame | peak memory |",
            "|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r.get("tag"):
            continue
        rows.append(f"| `{r['model']}` ({r['preset']}) | {r['scene']} | {r['train_minutes']:g} min | {r['steps']} | "
                    f"{r['train_rays_per_second']:,.0f} | {r['threads']} | {r['render_seconds_per_image']:.2f} | "
                    f"{r['peak_memory_gb']:.1f} GB |")
    return rows


def interpolation_rows(results: list[dict]) -> list[str]:
    runs = [r for r in results if r.get("holdout_times") and r.get("tag", "") in ("interp", "abl-base")]
    if not runs:
        return []
    rows = ["| model | scene | training | held-out training times: PSNR / SSIM (frames) | test split PSNR / SSIM |",
            "|---|---|---|---|---|"]
    for r in runs:
        rows.append(f"| `{r['model']}` | {r['scene']} | {r['train_minutes']:g} min, every {r['holdout_times']}-th "
                    f"time held out | {r['heldout_times_psnr']:.2f} / {r['heldout_times_ssim']:.3f} "
                    f"({r['heldout_times_images']}) | {r['psnr']:.2f} / {r['ssim']:.3f} |")
    return rows


VARIANT_MEANING = {  # ablation (abl-*) and tuning (tune-*) tags
    "no-time-planes": "the static `fast` field (no space-time planes; fastdyn's samples per step and step size)",
    "no-smoothness": "no temporal smoothness",
    "time-resolution-16": "16 time cells instead of 32",
    "time-bins-4": "a time-aware occupancy grid (4 stretches of the clip) instead of the union over time",
    "no-occupancy": "no occupancy grid (every cell marched)",
    "no-early-stop": "no early ray termination",
    "white-background": "a fixed white training background instead of random colours",
    "2e17-samples": "steps of 2^17 samples instead of 2^15 (4x the rays per step, fewer steps)",
    "adam-0.99": "Adam with instant-ngp's beta2 = 0.99 and eps = 1e-15 instead of 0.999 and 1e-8",
    "tv-1e-4": "total variation on the space planes (weight 1e-4) added",
    "levels-64": "four plane levels, 64 to 512 cells (the 32-cell level dropped)",
    "steps-per-cell-2": "2 marching steps per occupancy cell instead of 4 (half the samples per ray)",
    "4-steps-per-cell": "4 marching steps per occupancy cell instead of 2 (twice the samples per ray)",
    "lr-3e-2": "learning rate 3e-2 -> 3e-3 instead of 2e-2 -> 2e-3",
    "staticness-1e-3": "K-Planes' L1 pull of the time planes towards 1 (static), weight 1e-3, added",
    "staticness-1e-4": "K-Planes' L1 pull of the time planes towards 1 (static), weight 1e-4, added",
    "smoothness-1e-2": "temporal smoothness weight 1e-2 instead of 1e-3",
    "lambertian": "colour without the view direction (a Lambertian field)",
    "smoothness-1e-2-samples-2e14": "temporal smoothness 1e-2 and steps of 2^14 samples instead of 2^15",
    "smoothness-1e-2-steps-per-cell-1": "temporal smoothness 1e-2 and 1 marching step per occupancy cell instead of 2",
    "smoothness-1e-2-time-resolution-16": "temporal smoothness 1e-2 and 16 time cells instead of 32",
    "smoothness-1e-2-levels-256": "temporal smoothness 1e-2 and four plane levels, 32 to 256 cells (the 512 level "
                                  "dropped: 2.8 million parameters instead of 9.2)",
    "fastdef": "the `fastdef` model (the static field through a grid deformation) instead of `fastdyn`",
}


def variant_analysis(results: list[dict], prefix: str = "abl-") -> list[str]:
    """One sentence per variant (tag ``<prefix>...``): its PSNR and speed against ``<prefix>base`` on the same
    scene."""
    lines = []
    for base in (r for r in results if r.get("tag") == prefix + "base"):
        for r in results:
            tag = r.get("tag", "")
            if not tag.startswith(prefix) or tag == base["tag"] or r["scene"] != base["scene"]:
                continue
            what = VARIANT_MEANING.get(tag[len(prefix):], tag[len(prefix):])
            delta = r["psnr"] - base["psnr"]
            speed = r["train_rays_per_second"] / base["train_rays_per_second"]
            render = r["render_seconds_per_image"] / base["render_seconds_per_image"]
            effect = "costs" if delta < -0.3 else "gains" if delta > 0.3 else "changes little:"
            held = ""
            if "heldout_times_psnr" in r and "heldout_times_psnr" in base:
                held = f", {r['heldout_times_psnr'] - base['heldout_times_psnr']:+.2f} dB on the held-out times"
            lines.append(f"- {what} ({base['scene']}): {effect} {delta:+.2f} dB on the test views{held}; "
                         f"{speed:.2f}x the training rays/s ({r['steps']} steps against {base['steps']}), "
                         f"{render:.2f}x the render time.")
    return lines


def variant_rows(results: list[dict], prefix: str = "abl-") -> list[str]:
    runs = [r for r in results if r.get("tag", "").startswith(prefix)]
    if not runs:
        return []
    rows = ["| variant | scene | overrides | steps | rays/s | test PSNR | SSIM | held-out times PSNR | "
            "render s / frame |", "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["scene"], r["tag"] != prefix + "base", r["tag"])):
        overrides = ", ".join(f"`{k}={v}`" for k, v in r["overrides"].items()) or "(the preset of the day)"
        held = f"{r['heldout_times_psnr']:.2f}" if "heldout_times_psnr" in r else "-"
        rows.append(f"| {r['tag'][len(prefix):]} (`{r['model']}`) | {r['scene']} {'x'.join(map(str, r['resolution']))} "
                    f"| {overrides} | {r['steps']} | {r['train_rays_per_second']:,.0f} | {r['psnr']:.2f} | "
                    f"{r['ssim']:.3f} | {held} | {r['render_seconds_per_image']:.2f} |")
    return rows


def comparison_rows(results: list[dict],
                    prefixes: tuple[str, ...] = ("ab-", "tune15-", *HEADLINE_COPIES)) -> list[str]:
    """The 15-minute single-change runs with their recorded time cells and the clip ends' gap (:func:`end_gap`)."""
    runs = [r for r in results if r.get("tag", "").startswith(prefixes) and "field" in r]
    if not runs:
        return []
    rows = ["| run | scene | overrides | time cells | plane kernel | steps | rays/s | test PSNR | SSIM | "
            "ends below the rest |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["scene"], r["tag"])):
        overrides = ", ".join(f"`{k}={v}`" for k, v in r["overrides"].items()) or "-"
        cells = "centred" if r["field"].get("time_centred") else "corner-aligned"
        gap = end_gap(r)
        rows.append(f"| {r['tag']} | {r['scene']} | {overrides} | {cells} | {plane_kernel(r)} | {r['steps']} | "
                    f"{r['train_rays_per_second']:,.0f} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
                    f"{'-' if gap is None else f'{gap:.2f} dB'} |")
    return rows


DEAD_SHARE = 0.5  # a run whose dense points' colour logits are mostly beyond the live range has lost its colour


def load_colour_health(root: Path) -> dict[str, dict]:
    """``bench/results/colour_health/*.json`` (``bench/colour_health.py``) by the run folder they looked into."""
    health = {}
    for path in sorted((root / "bench" / "results" / "colour_health").glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise InputError(f"cannot read {path} ({error}); rerun bench/colour_health.py on its run") from None
        health[record["run"]] = record
    return health


def _checked(record: dict, health: dict[str, dict]) -> bool:
    """Whether ``health`` looked into this record's run as it ended (a folder can be reused by a later run)."""
    return record.get("run") in health and health[record["run"]].get("step") == record["steps"]


def colour_rows(results: list[dict], health: dict[str, dict]) -> list[str]:
    """Each checked run: its colour logits (where they sit against the sigmoid's live range) beside its PSNR."""
    runs = [(r, health[r["run"]]) for r in results if _checked(r, health)]
    if not runs:
        return []
    rows = ["| run | scene | `color_leak` | minutes | steps | PSNR (views) | logits 1 / 50 / 99 % | beyond the live "
            "range | colour |", "|---|---|---|---|---|---|---|---|---|"]
    for r, h in sorted(runs, key=lambda pair: (pair[0]["scene"], pair[0].get("tag", ""))):
        low, mid, high = h["logit_quantiles_1_50_99"]
        share = h["share_beyond_live_range"]
        rows.append(f"| {r.get('tag') or '(headline)'} | {r['scene']} | {h['field']['color_leak']:g} | "
                    f"{r['train_minutes']:g} | {r['steps']} | "
                    f"{r['psnr']:.2f} ({r.get('eval_images', len(r['per_image']))}) | "
                    f"{low:.1f} / {mid:.1f} / {high:.1f} | {share:.1%} | {'lost' if share > DEAD_SHARE else 'alive'} |")
    return rows


def colour_sentence(results: list[dict], health: dict[str, dict]) -> list[str]:
    """How many checked runs lost their colour, with and without the leak."""
    by_leak: dict[bool, list[bool]] = {}
    for r in results:
        if _checked(r, health):
            h = health[r["run"]]
            by_leak.setdefault(h["field"]["color_leak"] > 0, []).append(h["share_beyond_live_range"] > DEAD_SHARE)
    parts = [f"{what}: {sum(dead)} of {len(dead)} checked runs lost their colour"
             for leak, what in ((False, "without the leak"), (True, "with it")) if (dead := by_leak.get(leak))]
    sentence = "; ".join(parts) + "."
    return [sentence[0].upper() + sentence[1:]] if parts else []


def colour_section(results: list[dict], health: dict[str, dict]) -> list[str]:
    """The "Colour collapse" section: each checked run's colour logits, and how many lost their colour."""
    colours = colour_rows(results, health)
    if not colours:
        return []
    return ["## Colour collapse", "",
            "Some runs lose their colour for good: the colour MLP's logits fall deep into the sigmoid's flat "
            "tail, where no gradient brings them back, and every surface renders black. "
            "`bench/colour_health.py RUN` samples the box at random points and times, "
            "keeps those with density above 1 and records where their colour logits sit; beyond +-10 "
            "(`models.fast.LIVE_LOGIT`) the sigmoid is saturated. `color_leak` gives the colour a slope beyond "
            "that range (`models.fast.color_activation`). The `collapse-*` runs are 4 minutes on the "
            "15-minute learning-rate schedule (`--train-overrides '{\"seed\": S, \"schedule_minutes\": 15}'`) "
            "on 5 of the 20 test views: a collapse that comes later in a run does not show in them.", "",
            *colours, "", *colour_sentence(results, health), ""]


# ----------------------------------------------------------------------------------------------- figures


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
        record = _pick(results, NEW_MODEL, scene)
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
    current = {s: r["psnr"] for s in SCENES if (r := _pick(results, NEW_MODEL, s))}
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


# ------------------------------------------------------------------------------------------------ README


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _psnr_on(record: dict, other: dict) -> float:
    """``record``'s mean PSNR over the views ``other`` was scored on (runs may use different --every)."""
    names = {e["name"] for e in other["per_image"]}
    return float(np.mean([e["psnr"] for e in record["per_image"] if e["name"] in names]))


def headline_text(results: list[dict], averages: dict[str, float]) -> list[str]:
    lines = []
    runs = [_pick(results, NEW_MODEL, s) for s in SCENES]
    done = [r for r in runs if r]
    if done:
        minutes = sorted({r["train_minutes"] for r in done})
        mean = float(np.mean([r["psnr"] for r in done]))
        if len(done) == len(SCENES):
            verdict = ("it meets the 29 dB bar" + (" and the 30.5 dB goal" if mean >= GOAL else "")) \
                if mean >= TARGET else f"it is **{TARGET - mean:.1f} dB short of the 29 dB bar**"
            where = "the six scenes"
        else:
            verdict, where = "the six-scene average (the bar: 29 dB) is not measured yet", f"{len(done)} of six scenes"
        lines.append(f"- `{NEW_MODEL}` after {'/'.join(f'{m:g}' for m in minutes)} minutes of training per scene: "
                     f"**{mean:.2f} dB** average PSNR over {where}; {verdict}.")
    for model in ("tnerf", "dnerf"):
        picks = [r for r in (_pick(results, model, s) for s in SCENES) if r]
        if picks and done:
            pairs = [(p, _pick(results, NEW_MODEL, p["scene"])) for p in picks]
            pairs = [(p, f) for p, f in pairs if f]
            if pairs:
                gap = float(np.mean([_psnr_on(f, p) - p["psnr"] for p, f in pairs]))  # on the same views
                lines.append(f"- `{model}` at the same budget on {', '.join(p['scene'] for p, _ in pairs)}: "
                             f"`{NEW_MODEL}` is {gap:+.2f} dB against it on average, training "
                             f"{np.mean([f['train_rays_per_second'] / p['train_rays_per_second'] for p, f in pairs]):.0f}x "
                             f"more rays per second.")
    return lines


def _still_rising(runs: list[dict], window: float = 0.1) -> str:
    """Whether training PSNR still climbed over the last tenth of each run (last window against the one before)."""
    rising = []
    for r in runs:
        curve = [c["psnr"] for c in r.get("psnr_curve", [])]
        k = max(1, int(len(curve) * window))
        if len(curve) >= 2 * k + 1:
            rising.append((r["scene"], float(np.mean(curve[-k:]) - np.mean(curve[-2 * k:-k]))))
    if not rising:
        return ""
    up = [f"{scene} {gain:+.2f} dB" for scene, gain in rising if gain > 0.1]
    if not up:
        return "Training PSNR had levelled off by the end of every run."
    return (f"Training PSNR was still climbing over the last tenth of the budget on {len(up)} of {len(rising)} "
            f"scenes ({', '.join(up)}), so these runs are budget-limited.")


def analysis(results: list[dict], video: dict | None) -> list[str]:
    """The analysis paragraphs, each computed from the numbers in the tables above."""
    runs = [r for r in (_pick(results, NEW_MODEL, s) for s in SCENES) if r]
    if not runs:
        return []
    lines = []
    gaps = sorted(((r["psnr"] - PUBLISHED[r["scene"]][0], r) for r in runs), key=lambda g: g[0])
    worst, best = gaps[0], gaps[-1]
    lines.append(
        f"- **Against the published T-NeRF** (about a day of GPU training): `{NEW_MODEL}` is closest on "
        f"{best[1]['scene']} ({best[0]:+.2f} dB) and furthest on {worst[1]['scene']} ({worst[0]:+.2f} dB); the "
        f"gap over the scenes averages {np.mean([g for g, _ in gaps]):+.2f} dB. {_still_rising(runs)}")
    early, late = [], []
    for r in runs:
        timed = sorted((e["time"], e["psnr"]) for e in r["per_image"] if "time" in e)
        if len(timed) >= 6:
            third = len(timed) // 3
            early.append(np.mean([p for _, p in timed[:third]]))
            late.append(np.mean([p for _, p in timed[-third:]]))
    if early:
        lines.append(
            f"- **Over time**: the first third of each clip's evaluation views averages {np.mean(early):.2f} dB and "
            f"the last third {np.mean(late):.2f} dB. The time planes start at 1 (the static field), so no time is "
            "a canonical frame; what differs is how much of the object moves, and how fast, and at the clip's two "
            "ends, how many cameras train the time cells (below).")
    slow = min(runs, key=lambda r: r["train_rays_per_second"])
    fast = max(runs, key=lambda r: r["train_rays_per_second"])
    renders = [r["render_seconds_per_image"] for r in runs]
    lines.append(
        f"- **Speed**: from {slow['train_rays_per_second']:,.0f} training rays/s ({slow['scene']}) to "
        f"{fast['train_rays_per_second']:,.0f} ({fast['scene']}); nerfstudio's nerfacto trains about 470 rays/s on "
        f"this CPU. {min(renders):.1f}-{max(renders):.1f} s to render a 400x400 frame. A step is a fixed budget "
        "of samples, so rays/s is the inverse of the samples a ray needs: the occupancy grid keeps the union of "
        "every place the object visits, and rays that hit a surface stop soon after it.")
    fit = _fit_gaps(runs)
    if fit:
        lines.append(
            f"- **Fitting against generalising**: over the last tenth of each run the training batches score "
            f"{min(t for _, t, _ in fit):.1f}-{max(t for _, t, _ in fit):.1f} dB, the evaluation views "
            f"{min(e for _, _, e in fit):.1f}-{max(e for _, _, e in fit):.1f}; the gap is widest on "
            + ", ".join(f"{scene} ({t - e:.1f} dB)" for scene, t, e in sorted(fit, key=lambda f: f[2] - f[1])[:2])
            + ". Training batches are scored on the random background colours, which an empty ray matches "
            "exactly, so they read high; still, a gap of several dB says the field explains its own frames far "
            "better than new views at new times: each time is seen by a few frames only, and the time planes can "
            "give each of them its own appearance. What ties neighbouring times together (the smoothness tuning "
            "runs above) is what helped there" + _smoothness_abs(results) + ".")
    lines += _levels_sentence(results)
    lines += _kernel_sentence(results)
    lines += _preset_change_sentence(results)
    lines += _channels_sentence(results)
    lines += _budget_sentence(results)
    lines += _time_ends_sentence(results)
    lines += _deformation_sentence(results)
    motion = [r for r in runs if "camera_step_deg_median" in r]
    if motion:
        teleport = float(np.median([r["camera_step_deg_median"] for r in motion]))
        sentence = (f"- **What monocular capture can recover**: the D-NeRF cameras turn a median {teleport:.0f}° "
                    "around the subject from one frame to the next: they teleport (DyCheck, Gao et al. 2022), so "
                    "every short stretch of time is seen from all sides and a dynamic model is fed what is, in "
                    "effect, a multi-view capture.")
        if video and "camera_step_deg_median" in video:
            name = video["source"].rsplit("/", 1)[-1]
            sentence += (f" The handheld `{name}` turns {video['camera_step_deg_median']:.2f}° "
                         f"a frame ({video['camera_span_deg']:.0f}° over the whole clip): at any one time the cat is "
                         "seen from one viewpoint, so its shape at that time is not constrained from the side, and "
                         "a frozen-time orbit can only be as good as the priors (smooth time planes, the static "
                         "background, which every frame sees) make it. The static background is reconstructed "
                         "from the camera's motion; the moving cat is, at best, a plausible surface facing the "
                         "camera, and views far from the captured path show it.")
        lines.append(sentence)
    return lines


def _ab_runs(results: list[dict], settings: set[str] | frozenset[str]) -> list[dict]:
    """The new model's 15-minute ``ab-`` runs on all evaluation views that override some of ``settings`` and
    nothing else."""
    return [r for r in results if r["model"] == NEW_MODEL and r.get("tag", "").startswith("ab-")
            and r["train_minutes"] == 15 and r.get("every", 1) == 1
            and r["overrides"] and set(r["overrides"]) <= set(settings)]


def plane_kernel(record: dict) -> str:
    """The plane kernel that trained a run (records from before the fused kernel name none: grid_sample)."""
    return record.get("plane_kernel", "grid_sample")


def _same_model_but(base: dict, run: dict) -> bool:
    """Whether ``run`` is ``base``'s field with ``run``'s overrides: the same field settings apart from the
    overridden ones, which ``base`` holds at other values."""
    fields = base.get("field", {}), run.get("field", {})
    keys = set(fields[0]) | set(fields[1])
    return {k for k in keys if fields[0].get(k) != fields[1].get(k)} == set(run["overrides"]) & keys


def _baseline(results: list[dict], run: dict) -> dict | None:
    """The run to hold an A/B against: the newest of its scene's headline run and the kept copies of earlier
    headlines (:data:`HEADLINE_COPIES`) that the same plane kernel trained and that is the A/B's model without its
    overrides (:func:`_same_model_but`)."""
    for tag in ("", *HEADLINE_COPIES):
        base = _pick(results, NEW_MODEL, run["scene"], tag)
        if base is not None and plane_kernel(base) == plane_kernel(run) and _same_model_but(base, run):
            return base
    return None


def _same_setup(old: dict, new: dict) -> bool:
    """Whether two runs trained the same field with the same overrides for the same minutes."""
    return (old["field"] == new["field"] and old["overrides"] == new["overrides"]
            and old["train_minutes"] == new["train_minutes"])


def _pair_changes(pairs: list[tuple[dict, dict]]) -> tuple[list[float], float, str]:
    """Over (earlier, later) runs of the same scenes: the PSNR gains, the mean ratio of steps, and each scene's gain
    and steps as a list for a sentence."""
    gains = [new["psnr"] - old["psnr"] for old, new in pairs]
    ratio = float(np.mean([new["steps"] / old["steps"] for old, new in pairs]))
    listed = "; ".join(f"{new['scene']} {new['psnr'] - old['psnr']:+.2f} dB ({old['steps']:,} -> {new['steps']:,} "
                       "steps)" for old, new in pairs)
    return gains, ratio, listed


def _kernel_sentence(results: list[dict]) -> list[str]:
    """The ``grid-sample`` runs against the same preset's newest run with the other kernel (the headline or a kept
    copy): what faster steps alone gave."""
    pairs = []
    for scene in SCENES:
        old = _pick(results, NEW_MODEL, scene, KERNEL_BASE_TAG)
        if old is None:
            continue
        news = [_pick(results, NEW_MODEL, scene, tag) for tag in ("", *HEADLINE_COPIES) if tag != KERNEL_BASE_TAG]
        new = next((r for r in news if r and plane_kernel(r) != plane_kernel(old) and _same_setup(old, r)), None)
        if new is not None:
            pairs.append((old, new))
    if not pairs:
        return []
    gains, ratio, listed = _pair_changes(pairs)
    verdict = ("More steps of the same model still buy quality at this budget." if np.mean(gains) > 0 else
               "More steps of the same model bought nothing at this budget.")
    return [f"- **Faster steps, same model**: the fused plane kernel and flushed denormals (the same numbers per "
            f"step, `models/fused.py`) gave the preset {ratio:.2f}x the steps in {pairs[0][1]['train_minutes']:g} "
            f"minutes and {np.mean(gains):+.2f} dB on average over {len(pairs)} scenes, higher on "
            f"{sum(g > 0 for g in gains)}: {listed}. {verdict}"]


def _preset_change_sentence(results: list[dict]) -> list[str]:
    """The headline runs against the newest kept copy (:data:`HEADLINE_COPIES`) of the same kernel and budget whose
    field differs: what the preset's last change of its field gave on the six scenes."""
    for tag in HEADLINE_COPIES:
        pairs = [(_pick(results, NEW_MODEL, s, tag), _pick(results, NEW_MODEL, s)) for s in SCENES]
        pairs = [(old, new) for old, new in pairs if old and new and plane_kernel(old) == plane_kernel(new)
                 and old["train_minutes"] == new["train_minutes"] and old["field"] != new["field"]]
        if pairs:
            break
    else:
        return []
    old_field, new_field = pairs[0][0]["field"], pairs[0][1]["field"]
    changed = ", ".join(f"`{k}` {old_field.get(k, '-')} -> {new_field.get(k, '-')}"
                        for k in sorted(set(old_field) | set(new_field)) if old_field.get(k) != new_field.get(k))
    gains, ratio, listed = _pair_changes(pairs)
    lower = [_per_view_lower(new, old) for old, new in pairs]
    return [f"- **The preset's last change** ({changed}; the earlier runs are the `{tag}` records): "
            f"{np.mean(gains):+.2f} dB on average over {len(pairs)} scenes at {ratio:.2f}x the steps, higher on "
            f"{sum(g > 0 for g in gains)} scenes and {sum(v - n for n, v in lower)} of {sum(v for _, v in lower)} "
            f"views: {listed}."]


def _per_view_lower(run: dict, base: dict) -> tuple[int, int]:
    """On how many of the views both runs scored ``run`` is lower than ``base``, and of how many."""
    theirs = {e["name"]: e["psnr"] for e in base["per_image"]}
    shared = [(e["psnr"], theirs[e["name"]]) for e in run["per_image"] if e["name"] in theirs]
    return sum(a < b for a, b in shared), len(shared)


def _channels_sentence(results: list[dict]) -> list[str]:
    """The 15-minute ``ab-`` runs that change only the planes' channels, against their preset run
    (:func:`_baseline`)."""
    lines = []
    for run in _ab_runs(results, {"channels"}):
        base = _baseline(results, run)
        if base is None:
            continue
        lower, views = _per_view_lower(run, base)
        was = base.get("field", {}).get("channels", "the preset's")
        lines.append(
            f"- **Wider planes** ({run['scene']}, 15 minutes, `{plane_kernel(run)}` kernel): "
            f"{run['overrides']['channels']} channels a plane, not {was}, scored {run['psnr']:.2f} dB against "
            f"{base['psnr']:.2f}, lower on {lower} of {views} views, at {run['steps'] / base['steps']:.2f}x the steps "
            f"({run['steps']:,} against {base['steps']:,}).")
    return lines


def _smoothness_abs(results: list[dict]) -> str:
    """The 15-minute ``ab-`` runs that change only the temporal smoothness, against their scene's preset run
    (:func:`_baseline`)."""
    pairs = [(r, _baseline(results, r)) for r in _ab_runs(results, {"time_smoothness_weight"})]
    pairs = [(r, base) for r, base in pairs if base is not None]
    if not pairs:
        return ""
    preset = PRESETS[NEW_MODEL]["default"]["time_smoothness_weight"]
    return f", up to a point (the preset's weight is {preset:g}): " + "; ".join(
        f"smoothness {r['overrides']['time_smoothness_weight']:g} on {r['scene']} (15 minutes) scored "
        f"{r['psnr']:.2f} dB against the preset's {base['psnr']:.2f}" for r, base in pairs)


def _fit_gaps(runs: list[dict], window: float = 0.1) -> list[tuple[str, float, float]]:
    """(scene, mean training-batch PSNR over the last ``window`` of the run, evaluation PSNR) per run."""
    gaps = []
    for r in runs:
        curve = [c["psnr"] for c in r.get("psnr_curve", [])]
        if curve:
            gaps.append((r["scene"], float(np.mean(curve[-max(1, int(len(curve) * window)):])), r["psnr"]))
    return gaps


def plane_parameters(resolutions: tuple[int, ...], channels: int, time_resolution: int) -> int:
    """Parameters of K-Planes' six planes per level: three ``r x r`` space planes and three ``T x r`` space-time
    planes of ``channels`` each."""
    return sum(3 * channels * (r * r + time_resolution * r) for r in resolutions)


def _levels_sentence(results: list[dict]) -> list[str]:
    """The 512-cell level dropped (tuning tag ``tune-smoothness-1e-2-levels-256``) against the run that differs
    only by it (``tune-smoothness-1e-2``), on the same scene."""
    lines = []
    for run in (r for r in results if r.get("tag") == "tune-smoothness-1e-2-levels-256"):
        base = next((r for r in results if r.get("tag") == "tune-smoothness-1e-2" and r["scene"] == run["scene"]
                     and r["train_minutes"] == run["train_minutes"]), None)
        if base is None:
            continue
        # the run's levels are its override, the base had `fast`'s; runs from before records held the field had
        # `fast`'s channels and the preset's time cells
        planes = {"channels": PRESETS["fast"]["default"]["field"]["channels"],
                  "time_resolution": PRESETS[NEW_MODEL]["default"]["field"]["time_resolution"], **base.get("field", {})}
        five, four = (plane_parameters(levels, planes["channels"], planes["time_resolution"])
                      for levels in (PRESETS["fast"]["default"]["field"]["resolutions"], run["overrides"]["resolutions"]))
        lines.append(
            f"- **Fewer parameters, more steps**: the 512-cell level held {(five - four) / 1e6:.1f} of the planes' "
            f"{five / 1e6:.1f} million parameters. Without it, {run['train_minutes']:g} minutes on {run['scene']} "
            f"score {run['psnr']:.2f} dB against {base['psnr']:.2f}, at "
            f"{run['train_rays_per_second'] / base['train_rays_per_second']:.1f}x the training rays/s ({run['steps']} "
            f"steps against {base['steps']}): on a CPU the finest level's gradient and Adam update cost more in "
            "steps than it gave in detail at 400x400, so the preset now stops at 256 cells.")
    return lines


SAMPLING_KEYS = frozenset({"target_samples", "steps_per_cell", "early_stop"})  # how a step spends its samples


def rays_seen(record: dict) -> float:
    """Training rays a run traced in all: its rays/s over its training seconds."""
    return record["train_rays_per_second"] * record.get("train_seconds", 60.0 * record["train_minutes"])


def _rising_with(runs: list[dict], key) -> bool:
    """Whether the runs' PSNRs never fall when the runs are sorted by ``key``."""
    scores = [r["psnr"] for r in sorted(runs, key=key)]
    return all(a <= b for a, b in zip(scores, scores[1:]))


def _budget_sentence(results: list[dict]) -> list[str]:
    """Per scene, the 15-minute headline run against the 15-minute ``ab-`` runs that change only how samples are
    spent (:data:`SAMPLING_KEYS`): whether the score follows the steps taken or the rays seen."""
    lines = []
    for scene in SCENES:
        variants = [r for r in _ab_runs(results, SAMPLING_KEYS) if r["scene"] == scene]
        base = _baseline(results, variants[0]) if variants else None
        if base is None or base["train_minutes"] != 15:
            continue
        variants = [r for r in variants if _baseline(results, r) is base]  # those made against the same run
        runs = [base, *variants]
        if _rising_with(runs, rays_seen) and not _rising_with(runs, lambda r: r["steps"]):
            verdict = ("The score follows the rays seen, not the steps taken: a cheaper step helps only where it "
                       "also traces more rays.")
        else:
            verdict = "Neither the steps taken nor the rays seen order the scores alone."
        listed = "; ".join(f"{', '.join(f'`{k}={v}`' for k, v in r['overrides'].items())}: {r['steps']:,} steps, "
                           f"{rays_seen(r) / 1e6:.1f} million rays, {r['psnr']:.2f} dB" for r in variants)
        which = "the preset" if not base.get("tag") else f"the preset (`{plane_kernel(base)}` kernel, as these)"
        lines.append(f"- **Steps or rays** ({scene}, 15 minutes): {which} took {base['steps']:,} steps and "
                     f"traced {rays_seen(base) / 1e6:.1f} million rays for {base['psnr']:.2f} dB; {listed}. "
                     f"{verdict}")
    return lines


def end_gap(record: dict) -> float | None:
    """Mean PSNR of a run's evaluation views at other times minus that of the views at its first and last time
    (positive: the clip's ends score lower); None without times."""
    timed = [(e["time"], e["psnr"]) for e in record["per_image"] if "time" in e]
    if len(timed) < 3:
        return None
    first, last = min(t for t, _ in timed), max(t for t, _ in timed)
    ends = [p for t, p in timed if t in (first, last)]
    inner = [p for t, p in timed if t not in (first, last)]
    return float(np.mean(inner) - np.mean(ends))


def _time_ends_sentence(results: list[dict]) -> list[str]:
    """The clip ends' PSNR gap (:func:`end_gap`) of the full 15-minute ``fastdyn`` runs, corner-aligned time cells
    (the runs' recorded field settings without ``time_centred``) against centred ones."""
    runs = [r for r in results if r["model"] == NEW_MODEL and "field" in r and r["scene"] in SCENES
            and r.get("every", 1) == 1 and r["train_minutes"] == 15 and end_gap(r) is not None]
    groups = [[r for r in runs if bool(r["field"].get("time_centred")) == centred] for centred in (False, True)]
    if not all(groups):
        return []

    def listing(group: list[dict]) -> str:
        return ", ".join(f"{r['scene']}{' (' + r['tag'] + ')' if r.get('tag') else ''} {end_gap(r):.1f}"
                         for r in sorted(group, key=lambda r: (r["scene"], r.get("tag", ""))))

    corner, centred = groups
    return [
        f"- **The clip's ends**: in the 15-minute runs with the first and last time cells on t = 0 and t = 1 "
        f"(corner-aligned, {len(corner)} runs), the evaluation views at the first and last time scored "
        f"{np.mean([end_gap(r) for r in corner]):.2f} dB below the others on average ({listing(corner)} dB). An "
        "end cell is trained only by the frames on its inner side, half the cameras an inner cell sees, so new "
        "views there are less constrained. With the cells centred on equal stretches of the clip "
        f"(`time_centred`, {len(centred)} runs), where each end cell also holds the half stretch beyond it, the "
        f"gap is {np.mean([end_gap(r) for r in centred]):.2f} dB ({listing(centred)} dB)."]


def _deformation_sentence(results: list[dict]) -> list[str]:
    """``fastdef`` (tuning tag ``tune-fastdef``) against ``fastdyn``'s ``tune-base`` on the same scene."""
    lines = []
    for run in (r for r in results if r["model"] == "fastdef" and r.get("tag") == "tune-fastdef"):
        base = next((r for r in results if r["model"] == NEW_MODEL and r.get("tag") == "tune-base"
                     and r["scene"] == run["scene"] and r["train_minutes"] == run["train_minutes"]), None)
        if base is None:
            continue
        lines.append(
            f"- **A deformation on a grid (`fastdef`)**: the static field seen through a deformation of K-Planes' "
            f"six planes should share one canonical texture across all frames. After {run['train_minutes']:g} "
            f"minutes on {run['scene']} it scores {run['psnr']:.2f} dB against `{NEW_MODEL}`'s {base['psnr']:.2f}, "
            f"at {run['train_rays_per_second'] / base['train_rays_per_second']:.2f}x the training rays/s "
            f"({run['steps']} steps against {base['steps']}): every sample evaluates two plane encodings, and the "
            "deformation learns only through the canonical planes' gradient with respect to position, which a "
            "bilinear cell gives over one cell's width. It stays a model to try with longer budgets or a "
            "coarse-to-fine deformation; at this budget the space-time planes are the better CPU path.")
    return lines


def write_report(out: Path, root: Path | None = None) -> Path:
    out = Path(out)
    root = Path(root) if root else Path(__file__).resolve().parents[1]
    results = load_results(root)
    if not results:
        raise InputError("no dynamic results under bench/results/dynamic; run bench/dynamic.py first")
    out.mkdir(parents=True, exist_ok=True)
    rows, averages = headline_rows(results)
    have_curve = psnr_over_time_figure(out, results) or (out / "psnr_vs_time.png").exists()
    have_renders = renders_figure(out, root, results) or current_renders(out, results)
    video_path = root / "bench" / "results" / "dynamic_video.json"
    video = json.loads(video_path.read_text()) if video_path.exists() else None
    text = [
        "# Dynamic scenes: `tnerf`, `dnerf` and the new `fastdyn` and `fastdef` on the D-NeRF scenes", "",
        "Generated by `vidnerf report-dynamic` from the result files of `bench/dynamic.py` ("
        + ", ".join(sorted({f"`{r['file'].rsplit('/', 1)[0]}/`" for r in results}))
        + ") and `bench/dynamic_video.py`. All timings are wall-clock on this 2-core CPU without a GPU; each "
        "result file records its command's settings, the torch version and thread count.", "",
        "## Headline", "", *headline_text(results, averages), "", *rows, "", *subset_note(results),
        "Published numbers: Pumarola et al. 2021, Table 1 (400x400, about a day of GPU training each). "
        "lego is scored on `val` (its test scene is known to differ).", "",
        "### Speed and memory", "", *speed_rows(results), "",
    ]
    if have_renders:
        text += ["Evaluation views at the earliest, a middle and the latest evaluation time, one scene per row in the "
                 "table's order; each pair is ground truth, then `fastdyn`'s render:",
                 "", "![renders](renders.jpg)", ""]
    if have_curve:
        text += ["PSNR of each evaluation view against its time (`fastdyn`):", "", "![psnr vs time](psnr_vs_time.png)",
                 ""]
    interpolation = interpolation_rows(results)
    if interpolation:
        text += ["## Time interpolation", "",
                 "Every k-th training frame (in time order) is held out of training (`vidnerf train --holdout-times "
                 "k`) and scored afterwards (`vidnerf eval RUN --split heldout_times`): those frames are at times the "
                 "model never saw, between times it did.", "", *interpolation, ""]
    ablations, tuning = variant_rows(results, "abl-"), variant_rows(results, "tune-")
    if ablations:
        text += ["## Ablations of `fastdyn`", "",
                 "Each run changes one thing against `abl-base` (the `fastdyn` preset) at the same training budget "
                 "(`bench/dynamic.py --ablations`); at a fixed budget a change that slows steps also means fewer "
                 "steps.", "", *ablations, "", *variant_analysis(results, "abl-"), ""]
    comparisons = comparison_rows(results)
    if comparisons:
        text += ["## 15-minute comparisons of `fastdyn`", "",
                 "Single changes at the headline budget (`bench/dynamic.py --tag ab-... | tune15-... --overrides "
                 "...`), all 20 evaluation views, to compare with each other and with the preset's run of their "
                 "scene that differs only by the run's overrides and was made with the same plane kernel: the headline, "
                 "or the kept copy of the headline they were made against (`ch8`: the fused kernel's runs with 8 "
                 "channels a plane; `grid-sample`: the runs before the fused kernel). This machine's speed drifts (the "
                 "same late step took 176 and 248 ms hours apart): compare the steps too.", "", *comparisons, ""]
    text += colour_section(results, load_colour_health(root))
    if tuning:
        text += ["## Tuning runs of `fastdyn`", "",
                 "Settings tried against `tune-base` (the `fastdyn` preset when the runs were made: each run's "
                 "`config.json` records every value) at a short budget, to choose the preset "
                 "(`bench/dynamic.py --tag tune-... --overrides ...`); the same caveat on fixed budgets applies.", "",
                 *tuning, "", *variant_analysis(results, "tune-"), ""]
    if video:
        text += video_section(out, root, video)
    motion = camera_motion_rows(results, video)
    if motion:
        text += ["## Camera motion of the captures", "",
                 "How far the camera turns around the scene centre between consecutive frames in time order "
                 "(`pipeline.evaluate.camera_motion`):", "", *motion, ""]
    text += ["## Analysis", "", *analysis(results, video), ""]
    missing = [f"`{m}` (`bench/dynamic.py --models {m}`)" for m in ("tnerf", "dnerf")
               if not any(_pick(results, m, s) for s in SCENES)]
    missing += ["the ablations (`bench/dynamic.py --ablations`)"] if not ablations else []
    missing += ["the time-interpolation check (`--holdout-times`)"] if not interpolation else []
    missing += ["the real video (`bench/dynamic_video.py`)"] if not video else []
    missing += ["renders of the current `fastdyn` runs (their run folders are gone: rerun `bench/dynamic.py "
                "--force`)"] if not have_renders and any(_pick(results, NEW_MODEL, s) for s in SCENES) else []
    if missing:
        text += ["## Not measured yet", "", *(f"- {item}" for item in missing), ""]
    atomic_write_bytes(out / "README.md", "\n".join(text).encode())
    return out / "README.md"


def camera_motion_rows(results: list[dict], video: dict | None) -> list[str]:
    """Median turn of the camera between consecutive frames (time order) around the scene centre."""
    from pipeline.datasets import load_dataset
    from pipeline.evaluate import camera_motion

    rows = ["| capture | camera turn per frame, median (mean) | frames |", "|---|---|---|"]
    seen = set()
    for r in results:
        data = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "dnerf" / r["scene"]
        if "camera_step_deg_median" not in r and data.exists():  # results written before it was recorded
            r.update(camera_motion(load_dataset(data, downscale=8)))  # cameras only: any resolution will do
        if "camera_step_deg_median" in r and r["scene"] not in seen:
            seen.add(r["scene"])
            rows.append(f"| D-NeRF {r['scene']} (train) | {r['camera_step_deg_median']:.1f}° "
                        f"({r['camera_step_deg_mean']:.1f}°) | {r.get('train_frames', '?')} |")
    if video and "camera_step_deg_median" in video:
        rows.append(f"| `{video['source']}` (ingested) | {video['camera_step_deg_median']:.2f}° "
                    f"({video['camera_step_deg_mean']:.2f}°) | {video['ingest']['registered']} |")
    return rows if len(rows) > 2 else []


def video_section(out: Path, root: Path, video: dict) -> list[str]:
    text = ["## A real monocular video", ""]
    for key, name in (("orbit", "video_orbit.jpg"), ("sweep", "video_sweep.jpg")):
        if key in video:
            video_strip(out, name, root / video[key])
    ingest = video.get("ingest", {})
    text.append(f"`{video.get('source', '?')}`: {ingest.get('registered', '?')} of {ingest.get('frames', '?')} frames "
                f"registered by `vidnerf ingest`; `{video.get('model', NEW_MODEL)}` trained for "
                f"{video.get('train_minutes', '?')} minutes; held-out frames: PSNR {_fmt(video.get('psnr'))}, SSIM "
                f"{_fmt(video.get('ssim'), 3)}.")
    text.append("")
    for name, caption in (("video_orbit.jpg", "frozen-time orbit (t = 0)"), ("video_sweep.jpg", "time sweep")):
        if (out / name).exists():
            text += [f"{caption}:", "", f"![{caption}]({name})", ""]
    return text
