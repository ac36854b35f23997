"""``vidnerf report-decomposition``: ``reports/decomposition/README.md`` from ``bench/decomposition.py``'s records.

Tables come from the records in ``bench/results/decomposition/``; the strips (input | full | static | dynamic |
mask) and the mesh views are made from the benchmark's runs under ``runs/bench_decomposition`` when they are on
this machine (else the committed pictures are kept); the analysis is prose written by hand from the numbers,
``analysis.md`` beside this file, included verbatim. Nothing here trains.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from geometry.errors import InputError
from pipeline.io import atomic_write_bytes

ANALYSIS = Path(__file__).with_name("analysis.md")
MAX_STRIP_WIDTH = 900
RESULTS = Path("bench") / "results" / "decomposition"
RUNS = Path("runs") / "bench_decomposition"
VARIANT_NOTES = {
    "decomp": "the default preset (robust static field for the first half, its trim relaxed from a tenth of the rays)",
    "entropy0": "no entropy (sample and mask)",
    "skew1": "entropy skew k = 1 (plain binary entropy)",
    "robust0": "no robust static field (it learns from the full render; area 1e-3, no persistence: the previous preset)",
    "shadow": "with the shadow field",
    "fastdyn": "fastdyn; its static layer is the space-only render (time planes = 1)",
}


def load_records(root: Path) -> dict[str, dict]:
    folder = root / RESULTS
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))} if folder.is_dir() else {}


def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def synthetic_rows(records: dict[str, dict]) -> list[str]:
    rows = ["| variant | what | seed | steps | PSNR (mean / pooled) | SSIM | mask IoU | mask F1 | static PSNR | "
            "static SSIM |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for variant, note in VARIANT_NOTES.items():
        # the headline run (seed 0), then any other seed's (bench/decomposition.py --seed N)
        keys = [f"synthetic_{variant}", *sorted(k for k in records if k.startswith(f"synthetic_{variant}_seed"))]
        for record in (records[k] for k in keys if k in records):
            m = record["metrics"]
            rows.append(f"| `{variant}` | {note} | {record.get('seed', 0)} | {record['train']['step']} | "
                        f"{_fmt(m['psnr'])} / {_fmt(m['psnr_pooled'])} | {_fmt(m['ssim'], 3)} | "
                        f"{_fmt(m.get('mask_iou'), 3)} | {_fmt(m.get('mask_f1'), 3)} | {_fmt(m.get('static_psnr'))} | "
                        f"{_fmt(m.get('static_ssim'), 3)} |")
    return rows


SCREENED = ("robust_final", "persistence_weight", "dynamic_area_weight", "entropy_skew", "robust_release",
            "error_sampling")
# the preset's values of SCREENED when the screen did not yet record the settings it resolved (until 2026-12-17)
EARLIER_PRESET = {"robust_final": 0.0, "persistence_weight": 3e-3, "dynamic_area_weight": 1e-2, "entropy_skew": 2.0,
                  "robust_release": 1.0, "error_sampling": 0.0}


def dynamic_field_label(resolved: dict) -> str:
    """The dynamic field a screen trained: space-time planes, fastdef's deformation, or a track (with or without
    the field's own time planes); looked up only in its own occupancy grid, and from when, if it was."""
    if resolved.get("dynamic_deformation"):
        label = "deformed"
    elif resolved.get("dynamic_track"):
        planes = (resolved.get("dynamic") or {}).get("time_resolution")
        label = f"track of {resolved['dynamic_track']} knots" + (" + space-time" if planes else ", rigid")
    else:
        label = "space-time"
    if resolved.get("dynamic_occupancy"):
        label += f", own grid from {resolved.get('dynamic_sparse_from', 0.0):g}"
        if resolved.get("dynamic_threshold") is not None:
            label += f" (empty below {resolved['dynamic_threshold']:g})"
    return label


def screen_video(record: dict) -> str:
    """The video a screen ran on (the synthetic one before screens recorded it)."""
    return record.get("video", "synthetic")


def screens_on(records: dict[str, dict], video: str) -> list[tuple[str, dict]]:
    """The screening records (name, record) that ran on ``video``."""
    return [(k, r) for k, r in records.items() if k.startswith("screen_") and screen_video(r) == video]


def screen_suffix(video: str, seed: int, minutes: float | None, chamfer: bool) -> str:
    """What ``bench/decomposition_screen.py`` adds to a setting's name for its record, before its ``--tag``."""
    return "".join([f"_{video}" if video != "synthetic" else "", f"_seed{seed}" if seed else "",
                    f"_{minutes:g}min" if minutes else "", "_chamfer" if chamfer else ""])


def override_value(value) -> str:
    """An override as a cell: a number as ``%g``, a field's settings as their ``key value`` pairs."""
    if isinstance(value, dict):
        return "(" + ", ".join(f"{key} {override_value(item)}" for key, item in value.items()) + ")"
    if isinstance(value, (list, tuple)):
        return "/".join(override_value(item) for item in value)
    return f"{value:g}" if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def cat_screen_rows(records: dict[str, dict]) -> list[str]:
    """The screens on cat.mp4's held-out training times: the full render of each setting (and of fastdyn), after a
    line that says how they ran; nothing without such screens."""
    def order(item: tuple[str, dict]) -> tuple:
        key, r = item
        return r.get("minutes") or 0, r["model"] != "decomp", r["setting"], r["seed"], key

    screens = sorted(screens_on(records, "cat"), key=order)
    if not screens:
        return []
    rows = ["Screening on cat.mp4's validation frames (`bench/decomposition_screen.py --video cat`: every 7th "
            "training frame held out, a time budget or a step count each, one run after another; the test frames "
            "above are not used):", "",
            "| setting | tag | model | overrides | seed | minutes | steps | held-out frames | "
            "full PSNR (mean / pooled) | training PSNR |", "|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for key, record in screens:
        m, overrides = record["metrics"], record.get("overrides") or {}
        changed = ", ".join(f"`{name}` {override_value(value)}" for name, value in overrides.items()) or "-"
        rows.append(f"| `{record['setting']}` | {screen_tag(key, record)} | {record['model']} | {changed} | "
                    f"{record['seed']} | {budget_minutes(record)} | {record['steps']} | {m.get('num_images', '-')} | "
                    f"{_fmt(m.get('psnr'))} / {_fmt(m.get('psnr_pooled'))} | {_fmt(record['train'].get('last_psnr'))} |")
    return rows + [""]


def budget_minutes(record: dict) -> str:
    """A screen's time budget in minutes, or "-" for one trained a step count."""
    return f"{record['minutes']:g}" if record.get("minutes") else "-"


def screen_tag(key: str, record: dict) -> str:
    """What a screen's record name adds after its setting, seed, budget and video (``--tag``: the day it ran
    beside others), or "-"."""
    suffix = screen_suffix(screen_video(record), record.get("seed", 0), record.get("minutes"), "_chamfer" in key)
    return key.removeprefix(f"screen_{record['setting']}{suffix}").lstrip("_") or "-"


def static_field_label(resolved: dict) -> str:
    """The static field's planes as a screen resolved them: its levels' cells and channels, or "-" for the
    records from before screens kept their settings."""
    field = resolved.get("field")
    if not field:
        return "-"
    return f"{'/'.join(str(r) for r in field['resolutions'])} x {field['channels']}"


def screen_rows(records: dict[str, dict]) -> list[str]:
    """The validation screens (``bench/decomposition_screen.py``) with the settings they varied as each run
    resolved them: the earlier preset's first, then the current one's (step budgets, then time budgets)."""
    def order(item: tuple[str, dict]) -> tuple:
        key, r = item
        return "resolved" in r, r.get("minutes") or 0, r["setting"], r["seed"], key

    screens = sorted(screens_on(records, "synthetic"), key=order)
    rows = [f"| setting | tag | seed | minutes | steps | {' | '.join(f'`{key}`' for key in SCREENED)} | "
            "static field (cells x channels) | dynamic field | mask IoU | static PSNR | full PSNR |",
            "|---|---|---:|---:|---:|" + "---:|" * len(SCREENED) + "---|---|---:|---:|---:|"]
    for key, record in screens:
        resolved = record.get("resolved", {**EARLIER_PRESET, **record.get("overrides", {})})
        values = " | ".join(f"{resolved.get(key, EARLIER_PRESET[key]):g}" for key in SCREENED)
        m = record["metrics"]
        dynamic = dynamic_field_label(resolved)
        rows.append(f"| `{record['setting']}` | {screen_tag(key, record)} | {record['seed']} | {budget_minutes(record)} | "
                    f"{record['steps']} | {values} | {static_field_label(resolved)} | {dynamic} | "
                    f"{_fmt(m.get('mask_iou'), 3)} | {_fmt(m.get('static_psnr'))} | {_fmt(m.get('psnr'))} |")
    return rows


def cat_rows(records: dict[str, dict]) -> list[str]:
    rows = ["| model | minutes | steps | PSNR (mean / pooled) | SSIM | rays/s |", "|---|---:|---:|---:|---:|---:|"]
    for model in ("decomp", "fastdyn"):
        record = records.get(f"cat_{model}")
        if record is None:
            continue
        m, t = record["metrics"], record["train"]
        rows.append(f"| `{model}` | {record['minutes']:g} | {t['step']} | {_fmt(m['psnr'])} / {_fmt(m['psnr_pooled'])} | "
                    f"{_fmt(m['ssim'], 3)} | {t['rays_per_second']:.0f} |")
    return rows


def export_rows(records: dict[str, dict]) -> list[str]:
    rows = ["| run | layer | depth | mesh vertices | triangles | points | dynamic clouds (points each) | render s | "
            "mesh s | points s | total s |", "|---|---|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for key, label in (("synthetic_decomp", "synthetic, decomp"), ("cat_decomp", "cat.mp4, decomp"),
                       ("lego_export", "lego 400x400, fast")):
        record = records.get(key)
        if record is None or "export" not in record:
            continue
        summary = record["export"].get("summary", record["export"])
        files, seconds = summary["files"], summary["seconds"]
        dynamic = files.get("dynamic")
        clouds = "-" if dynamic is None else f"{len(dynamic['files'])} ({', '.join(str(n) for n in dynamic['points'])})"
        depth = summary["config"].get("depth", "expected")  # exports before the median depth used the expected one
        rows.append(f"| {label} | {summary['layer']} | {depth} | {files.get('mesh', {}).get('vertices', '-')} | "
                    f"{files.get('mesh', {}).get('triangles', '-')} | {files.get('points', {}).get('points', '-')} | "
                    f"{clouds} | {_fmt(seconds.get('render'), 1)} | {_fmt(seconds.get('mesh'), 1)} | "
                    f"{_fmt(seconds.get('points'), 1)} | {_fmt(seconds.get('total'), 1)} |")
    return rows


def chamfer_lines(records: dict[str, dict]) -> list[str]:
    record = records.get("synthetic_decomp", {}).get("export")
    if not record or "chamfer" not in record:
        return []
    c = record["chamfer"]
    return [f"Chamfer distance of the exported static mesh to the true surfaces: **{c['chamfer']:.4f}** world units, "
            f"{100 * record['chamfer_fraction_of_extent']:.2f} % of the scene's extent ({record['extent']:g}); "
            f"mesh -> truth (accuracy) {c['accuracy']:.4f} (95th percentile {c['accuracy_p95']:.4f}), truth -> mesh "
            f"(completeness, {c['truth_points']} visible true points) {c['completeness']:.4f} (95th percentile "
            f"{c['completeness_p95']:.4f}).", ""]


def _load(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    image = iio.imread(path)
    return image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, axis=-1)


def strip_figure(out: Path, name: str, eval_dir: Path, truth_dir: Path | None, frames: list[str]) -> bool:
    """``name``: one row per frame, input | full | static | dynamic | mask (the layers the run has), from an eval
    folder; the input from the dataset's ``images/``."""
    import imageio.v3 as iio

    if not eval_dir.is_dir():
        return False
    rows = []
    kinds = [k for k in ("rgb", "static_rgb", "dynamic_rgb", "mask") if frames and
             (eval_dir / f"{frames[0]}_{k}.png").is_file()]
    for frame in frames:
        tiles = [eval_dir / f"{frame}_{kind}.png" for kind in kinds]
        if not tiles or not all(t.is_file() for t in tiles):
            continue
        images = [_load(t) for t in tiles]
        h, w = images[0].shape[:2]
        source = None
        if truth_dir is not None:
            for candidate in (truth_dir / "images" / f"{frame}.png", truth_dir / "images" / f"{frame}.jpg"):
                if candidate.is_file():
                    source = _load(candidate)
        if source is not None:
            import cv2

            images.insert(0, cv2.resize(source, (w, h), interpolation=cv2.INTER_AREA))
        rows.append(np.concatenate(images, axis=1))
    if not rows:
        return False
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    strip = np.concatenate(rows, axis=0)
    if strip.shape[1] > MAX_STRIP_WIDTH:  # committed media stay small
        import cv2

        scale = MAX_STRIP_WIDTH / strip.shape[1]
        strip = cv2.resize(strip, (MAX_STRIP_WIDTH, round(strip.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    atomic_write_bytes(out / name, iio.imwrite("<bytes>", strip, extension=".jpg", quality=85))
    return True


def mesh_figure(out: Path, name: str, export_dir: Path) -> bool:
    """Views of an export's static mesh (vertex colours) and of its dynamic point clouds, with matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import open3d as o3d

    mesh_path = export_dir / "mesh.ply"
    if not mesh_path.is_file():
        return False
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    vertices, colors = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
    pick = np.random.default_rng(0).permutation(len(vertices))[:60000]
    clouds = sorted(export_dir.glob("dynamic_t*.ply"))
    fig = plt.figure(figsize=(10, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.scatter(*vertices[pick].T, c=colors[pick] if len(colors) else "grey", s=0.3, depthshade=False)
    ax.set_title(f"static mesh ({len(vertices)} vertices)")
    aspect = np.ptp(vertices, axis=0) if len(vertices) else np.ones(3)
    ax.set_box_aspect(np.maximum(aspect, 1e-3 * aspect.max()))
    ax.view_init(elev=35, azim=-60)
    ax.set_axis_off()
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    ax2.scatter(*vertices[pick[:15000]].T, c="lightgrey", s=0.2, depthshade=False)
    cmap = plt.get_cmap("viridis")
    for k, path in enumerate(clouds):
        points = np.asarray(o3d.io.read_point_cloud(str(path)).points)
        if len(points):
            sub = points[np.random.default_rng(k).permutation(len(points))[:3000]]
            ax2.scatter(*sub.T, color=cmap(k / max(1, len(clouds) - 1)), s=0.6, depthshade=False)
    ax2.set_box_aspect(np.maximum(aspect, 1e-3 * aspect.max()))
    ax2.set_title(f"dynamic point clouds over time ({len(clouds)} times, dark -> light)")
    ax2.view_init(elev=35, azim=-60)
    ax2.set_axis_off()
    fig.tight_layout()
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=80)
    plt.close(fig)
    atomic_write_bytes(out / name, buffer.getvalue())
    return True


def write_report(out: Path, root: Path | None = None) -> Path:
    out = Path(out)
    root = Path(root) if root else Path(__file__).resolve().parents[2]
    records = load_records(root)
    if not records:
        raise InputError("no decomposition results under bench/results/decomposition; run bench/decomposition.py")
    out.mkdir(parents=True, exist_ok=True)
    runs = root / RUNS
    synthetic_frames = [f"frame_{i:05d}" for i in (7, 23, 39)]
    strip_figure(out, "synthetic_decomp.jpg", runs / "synthetic_decomp" / "eval" / "test", runs / "synthetic",
                 synthetic_frames)
    strip_figure(out, "synthetic_fastdyn.jpg", runs / "synthetic_fastdyn" / "eval" / "test", runs / "synthetic",
                 synthetic_frames)
    cat_eval = runs / "cat_decomp" / "eval" / "test"
    cat_frames = sorted(p.name.removesuffix("_mask.png") for p in cat_eval.glob("*_mask.png"))[::3] \
        if cat_eval.is_dir() else []
    strip_figure(out, "cat_decomp.jpg", cat_eval, runs / "cat_data", cat_frames[:3])
    mesh_figure(out, "synthetic_mesh.png", runs / "synthetic_decomp_export")
    mesh_figure(out, "cat_mesh.png", runs / "cat_decomp_export")
    cpu = next(iter(records.values())).get("cpu", {})
    figure = lambda name, caption: [f"{caption}:", "", f"![{caption}]({name})", ""] if (out / name).exists() else []  # noqa: E731
    text = [
        "# Static/dynamic decomposition (`decomp`) and 3D export", "",
        "Generated by `vidnerf report-decomposition` from `bench/results/decomposition/*.json` "
        "(`bench/decomposition.py`); the analysis below the tables is written by hand from these numbers. "
        f"CPU: {cpu.get('model', '?')}, {cpu.get('cores', '?')} cores, flags {', '.join(cpu.get('flags', []))}.", "",
        "## Synthetic video (ground truth for both layers)", "",
        "The demo's synthetic video (48 frames, trained and scored at 160x120 on its exact cameras; every 8th frame "
        "held out: novel views at novel times), 5 minutes of training each. Mask IoU/F1 pool every pixel of the "
        "held-out frames (mask > 0.5 against `masks/`); the static layer is scored against `static/`, the frames "
        "rendered without the moving sphere. PSNR: mean of per-image PSNRs / PSNR of the pooled MSE.", "",
        *synthetic_rows(records), "",
        *figure("synthetic_decomp.jpg", "`decomp` on held-out frames: input | full | static | dynamic | mask"),
        *figure("synthetic_fastdyn.jpg", "`fastdyn`: input | full | naive static layer (space-only render)"),
        *chamfer_lines(records),
        *figure("synthetic_mesh.png", "exported static mesh (TSDF of the static layer) and dynamic point clouds"),
        "## Screening on validation frames", "",
        "`bench/decomposition_screen.py`: 700 steps of `decomp` on the same video with every 7th training frame "
        "held out (`--holdout-times 7`) and scored (`--minutes`: a time budget instead, for settings that change "
        "a step's cost); the test frames above are never used to choose a setting (docs/TUNING.md). With a step "
        "budget the same seed gives the same run to every digit.", "",
        *screen_rows(records), "",
        "## cat.mp4 (a real monocular video)", "",
        "`vidnerf ingest` then 10 minutes of training each; held-out frames (every 8th). No ground truth of the "
        "layers exists, so only the full render is scored.", "",
        *cat_rows(records), "",
        *cat_screen_rows(records),
        *figure("cat_decomp.jpg", "`decomp` on cat.mp4's held-out frames: input | full | static | dynamic | mask"),
        *figure("cat_mesh.png", "cat.mp4: exported static mesh and dynamic point clouds"),
        "## Export", "",
        *export_rows(records), "",
        ANALYSIS.read_text().strip() if ANALYSIS.exists() else "", "",
    ]
    atomic_write_bytes(out / "README.md", "\n".join(text).encode())
    return out / "README.md"
