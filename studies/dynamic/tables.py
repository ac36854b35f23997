"""The dynamic report's tables (markdown rows) from the records: numbers only, no verdicts."""

from __future__ import annotations

import numpy as np

from studies.dynamic.records import (
    DEAD_SHARE,
    HEADLINE_COPIES,
    MODELS,
    PUBLISHED,
    SCENES,
    checked,
    end_gap,
    pick,
    plane_kernel,
    pooled_psnr,
)


def cell(record: dict | None) -> str:
    """``mean / pooled PSNR / SSIM`` of a record (``-`` without one)."""
    return f"{record['psnr']:.2f} / {pooled_psnr(record):.2f} / {record['ssim']:.3f}" if record else "-"


def headline_rows(results: list[dict]) -> list[str]:
    """Per-scene PSNR (mean of the images' and pooled) and SSIM of each model beside the published numbers, and
    each model's averages over the six."""
    models = [m for m in MODELS if any(pick(results, m, s) for s in SCENES)]
    rows = ["| scene (split) | " + " | ".join(f"`{m}` PSNR mean / pooled / SSIM" for m in models)
            + " | published T-NeRF / D-NeRF PSNR (pooled) |", "|---" * (len(models) + 2) + "|"]
    averages = {}
    for scene in SCENES:
        picks = [pick(results, m, scene) for m in models]
        split = next((p["split"] for p in picks if p), "no run")
        rows.append(f"| {scene} ({split}) | " + " | ".join(cell(p) for p in picks)
                    + f" | {PUBLISHED[scene][0]:.2f} / {PUBLISHED[scene][1]:.2f} |")
    for model in models:
        done = [pick(results, model, s) for s in SCENES]
        if all(done):
            averages[model] = (float(np.mean([d["psnr"] for d in done])), float(np.mean([pooled_psnr(d) for d in done])))
    pub = [float(np.mean([PUBLISHED[s][i] for s in SCENES])) for i in (0, 1)]
    rows.append("| **average of the six** | " + " | ".join(
        f"{averages[m][0]:.2f} / **{averages[m][1]:.2f}**" if m in averages else "(not all scenes)" for m in models)
        + f" | {pub[0]:.2f} / {pub[1]:.2f} |")
    return rows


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


def overrides_cell(record: dict, none: str = "-") -> str:
    """A run's model overrides as a table cell (``none`` when it ran the preset as it was); a run scored again
    without training (``bench/dynamic.py --rescore``) also names the record it came from and its render step."""
    cell = ", ".join(f"`{k}={v}`" for k, v in record["overrides"].items()) or none
    if "rescored_from" in record:
        cell += f" (`{record['rescored_from']}` rendered at {record['render_steps_per_cell']:g} steps a cell)"
    return cell


def variant_rows(results: list[dict], prefix: str = "abl-") -> list[str]:
    runs = [r for r in results if r.get("tag", "").startswith(prefix)]
    if not runs:
        return []
    rows = ["| variant | scene | overrides | steps | rays/s | test PSNR | SSIM | held-out times PSNR | "
            "render s / frame |", "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["scene"], r["tag"] != prefix + "base", r["tag"])):
        overrides = overrides_cell(r, "(the preset of the day)")
        held = f"{r['heldout_times_psnr']:.2f}" if "heldout_times_psnr" in r else "-"
        rows.append(f"| {r['tag'][len(prefix):]} (`{r['model']}`) | {r['scene']} {'x'.join(map(str, r['resolution']))} "
                    f"| {overrides} | {r['steps']} | {r['train_rays_per_second']:,.0f} | {r['psnr']:.2f} | "
                    f"{r['ssim']:.3f} | {held} | {r['render_seconds_per_image']:.2f} |")
    return rows


def comparison_rows(results: list[dict],
                    prefixes: tuple[str, ...] = ("ab-", "tune15-", *HEADLINE_COPIES)) -> list[str]:
    """The 15-minute single-change runs with their recorded time cells and the clip ends' gap (:func:`end_gap`);
    runs trained with held-out times (validation, fewer training frames) are left to their own table."""
    runs = [r for r in results if r.get("tag", "").startswith(prefixes) and "field" in r and not r.get("holdout_times")]
    if not runs:
        return []
    rows = ["| run | scene | overrides | time cells | plane kernel | steps | rays/s | test PSNR | SSIM | "
            "ends below the rest |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["scene"], r["tag"])):
        overrides = overrides_cell(r)
        cells = "centred" if r["field"].get("time_centred") else "corner-aligned"
        gap = end_gap(r)
        rows.append(f"| {r['tag']} | {r['scene']} | {overrides} | {cells} | {plane_kernel(r)} | {r['steps']} | "
                    f"{r['train_rays_per_second']:,.0f} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
                    f"{'-' if gap is None else f'{gap:.2f} dB'} |")
    return rows


def val_rows(results: list[dict], prefix: str = "val-") -> list[str]:
    """Screens scored on D-NeRF's ``val`` split (``bench/dynamic.py --split val --tag val-...``), each with the clip
    ends' gap (:func:`end_gap`): the validation that sees the ends, which held-out training times do not."""
    runs = [r for r in results if r.get("tag", "").startswith(prefix) and r.get("split") == "val"]
    if not runs:
        return []
    rows = ["| run | scene | overrides | steps | val PSNR (mean / pooled) | SSIM (valid) | ends below the rest |",
            "|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["scene"], r["tag"])):
        overrides = overrides_cell(r)
        gap = end_gap(r)
        rows.append(f"| {r['tag'][len(prefix):]} | {r['scene']} | {overrides} | {r['steps']} | {r['psnr']:.2f} / "
                    f"{r['psnr_pooled']:.2f} | {r['ssim_valid']:.3f} | {'-' if gap is None else f'{gap:.2f} dB'} |")
    return rows


def colour_rows(results: list[dict], health: dict[str, dict]) -> list[str]:
    """Each checked run: its colour logits (where they sit against the sigmoid's live range) beside its PSNR."""
    runs = [(r, health[r["run"]]) for r in results if checked(r, health)]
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


def camera_motion_rows(results: list[dict], video: dict | None) -> list[str]:
    """Median turn of the camera between consecutive frames (time order) around the scene centre, as the records
    carry it (``bench/dynamic.py`` and ``bench/dynamic_video.py`` write it)."""
    rows = ["| capture | camera turn per frame, median (mean) | frames |", "|---|---|---|"]
    seen = set()
    for r in results:
        if "camera_step_deg_median" in r and r["scene"] not in seen:
            seen.add(r["scene"])
            rows.append(f"| D-NeRF {r['scene']} (train) | {r['camera_step_deg_median']:.1f}° "
                        f"({r['camera_step_deg_mean']:.1f}°) | {r.get('train_frames', '?')} |")
    if video and "camera_step_deg_median" in video:
        rows.append(f"| `{video['source']}` (ingested) | {video['camera_step_deg_median']:.2f}° "
                    f"({video['camera_step_deg_mean']:.2f}°) | {video['ingest']['registered']} |")
    return rows if len(rows) > 2 else []
