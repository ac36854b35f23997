"""Benchmark: dynamic models on the shared D-NeRF scenes (400x400) -> bench/results/dynamic/<model>_<scene>.json.

Each (model, scene) trains for ``--minutes`` of training time, then renders the scene's evaluation split (``test``:
novel views at novel times, as the published numbers; lego's ``val`` too, kept beside) and records PSNR (mean
and pooled), SSIM (same and valid padding), training rays/s, peak resident memory and rendering seconds per frame.
Every pair runs in its own process, so peak memory is that run's. Pairs with a result file are skipped
(``--force`` reruns them), so an interrupted benchmark resumes where it stopped.

    .venv/bin/python bench/dynamic.py --models fastdyn --minutes 15
    .venv/bin/python bench/dynamic.py --models tnerf,dnerf --scenes hook,standup --minutes 15 --every 4
    .venv/bin/python bench/dynamic.py --models fastdyn --scenes hook --minutes 5 --holdout-times 10 --tag interp
    .venv/bin/python bench/dynamic.py --ablations --scenes standup --minutes 5 --downscale 2 --every 2 --holdout-times 10
    .venv/bin/python bench/dynamic.py --ablations abl-base,abl-no-smoothness --scenes standup --minutes 2 --downscale 2
    .venv/bin/python bench/dynamic.py --scenes standup --minutes 4 --tag tune-tv-1e-4 --overrides '{"tv_weight": 1e-4}'
    .venv/bin/python bench/dynamic.py --scenes jumpingjacks --split val --tag val-jitter --overrides '{"time_jitter": 0.02}'
    .venv/bin/python bench/dynamic.py --scenes hook,lego --rescore val-s43-merge-3k --tag val-s45-render-3

``--rescore TAG`` trains nothing: it scores the runs of the ``TAG`` records again, on their split, with what a
render does today (a render setting such as ``render_steps_per_cell`` decided after they were trained), or with
``--render-steps-per-cell S``, into records that keep the training's figures (steps, rays/s, the curve) and name
the records they came from.

With ``--holdout-times`` every ablation also scores the held-out training times: what each component does for
time interpolation, not only for the test views. Tuning runs (``--tag tune-<what>`` beside ``tune-base``) try a
setting at a short budget; the report tabulates them against their base as it does the ablations.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models import fused  # noqa: E402
from models.presets import PRESETS  # noqa: E402
from pipeline.data.datasets import load_dataset  # noqa: E402
from pipeline.evaluate import camera_motion, evaluate  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.train import TrainConfig, train  # noqa: E402

# The D-NeRF scenes this benchmark runs. Each is scored on test, as the published numbers are; lego also on val
# (its test scene is known to differ from its training one, and some later works report val), kept beside.
SCENES = ("bouncingballs", "hellwarrior", "hook", "jumpingjacks", "lego", "standup")
ALSO_SCORED = {"lego": "val"}

DNERF = ROOT / ".." / "shared" / "data" / "dnerf"
RESULTS = ROOT / "bench" / "results" / "dynamic"
# fastdyn's components, each switched off (or changed) alone: tag -> (model, model overrides, train overrides)
ABLATIONS = {
    "abl-base": ("fastdyn", {}, {}),
    # the static field (at fastdyn's samples per step): what the space-time planes add
    "abl-no-time-planes": ("fast", {key: PRESETS["fastdyn"]["default"][key] for key in ("target_samples",
                                                                                      "steps_per_cell")}, {}),
    "abl-no-smoothness": ("fastdyn", {"time_smoothness_weight": 0.0}, {}),
    "abl-time-resolution-16": ("fastdyn", {"time_resolution": 16}, {}),
    "abl-time-bins-4": ("fastdyn", {"time_bins": 4}, {}),  # a time-aware occupancy grid, four stretches
    "abl-no-occupancy": ("fastdyn", {"occupancy": False}, {}),
    "abl-no-early-stop": ("fastdyn", {"early_stop": 0.0}, {}),
    "abl-white-background": ("fastdyn", {}, {"random_background": False}),
    "abl-2e17-samples": ("fastdyn", {"target_samples": 2**17}, {}),
    "abl-4-steps-per-cell": ("fastdyn", {"steps_per_cell": 4.0}, {}),
}


def _without_options(argv: list[str], flags: tuple[str, ...], valued: tuple[str, ...]) -> list[str]:
    """``argv`` less the ``flags`` and the options in ``valued`` with their optional value (``--opt V``,
    ``--opt=V``): what each pair's subprocess is passed on."""
    kept, skip_value = [], False
    for arg in argv:
        if skip_value and not arg.startswith("--"):
            skip_value = False
            continue
        skip_value = arg in valued
        if arg in flags or arg in valued or arg.split("=")[0] in valued:
            continue
        kept.append(arg)
    return kept


def result_path(model: str, scene: str, tag: str) -> Path:
    return RESULTS / f"{model}_{scene}{'_' + tag if tag else ''}.json"


def run_one(args: argparse.Namespace, model: str, scene: str) -> dict:
    """Train and evaluate one pair in this process; returns the result record."""
    name = f"{model}_{scene}{'_' + args.tag if args.tag else ''}"
    run = ROOT / "runs" / "bench_dynamic" / name
    overrides = json.loads(args.overrides) if args.overrides else {}
    train_overrides = json.loads(args.train_overrides) if args.train_overrides else {}
    # --train-overrides may set steps too (a pair at equal steps, which a drift of the machine's speed cannot move;
    # --minutes then only caps the time)
    config = TrainConfig(**{"data": str(DNERF / scene), "model": model, "preset": args.preset, "steps": 10**7,
                            "max_minutes": args.minutes, "downscale": args.downscale,
                            "holdout_times": args.holdout_times, "model_overrides": overrides, **train_overrides})
    start = time.perf_counter()
    summary = train(config, run, overwrite=True)
    saved = json.loads((run / "config.json").read_text())
    record = {
        "cpu": cpu_record(), "model": model, "scene": scene, "tag": args.tag, "overrides": {**overrides, **train_overrides},
        "preset": saved["train"]["preset"], "field": saved["model"]["resolved"]["field"],  # every field setting
        "run": os.path.relpath(run, ROOT), "train_minutes": args.minutes, "steps": summary["step"],
        "train_seconds": summary["seconds"], "train_rays_per_second": summary["rays_per_second"],
        **scores(run, scene, args.split, args.every, args.holdout_times),
        **camera_motion(load_dataset(DNERF / scene, downscale=8)),  # cameras only
    }
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    record.update(
        peak_memory_gb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2),  # Linux: kB
        wall_seconds=round(time.perf_counter() - start, 1),
        # with each entry's step: a run whose machine was slow shows it from its first seconds
        psnr_curve=[{"seconds": r["seconds"], "step": r["step"], "psnr": r["psnr"]}
                    for r in log[:: max(1, len(log) // 50)]],
        torch=torch.__version__, threads=torch.get_num_threads(),
        plane_kernel=fused.kernel_name())
    return record


def scores(run: Path, scene: str, split: str, every: int, holdout_times: int,
           render_steps_per_cell: float | None = None) -> dict:
    """A trained run's evaluation fields of its record: ``split`` (lego's test also val), every ``every``-th
    view, and with ``holdout_times`` the held-out training times; with the render step they were rendered at
    (``render_steps_per_cell``, None: the run's)."""
    metrics = evaluate(run, split, every=every, render_steps_per_cell=render_steps_per_cell)
    record = {"split": split, "resolution": metrics["resolution"], "psnr": metrics["psnr"],
              "psnr_pooled": metrics["psnr_pooled"], "ssim": metrics["ssim"], "ssim_valid": metrics["ssim_valid"],
              "eval_images": metrics["num_images"], "every": every,
              "render_seconds_per_image": metrics["seconds_per_image"],  # with scoring and writing, as ever
              "render_only_seconds_per_image": metrics["render_seconds_per_image"],
              "render_steps_per_cell": metrics["render_steps_per_cell"], "per_image": metrics["per_image"]}
    if scene in ALSO_SCORED and split == "test":
        other = evaluate(run, ALSO_SCORED[scene], every=every, render_steps_per_cell=render_steps_per_cell)
        record["also_scored"] = {ALSO_SCORED[scene]: {k: other[k] for k in ("psnr", "psnr_pooled", "ssim", "ssim_valid",
                                                                          "num_images", "per_image")}}
    if holdout_times:  # the time-interpolation check: frames at training times never seen
        held = evaluate(run, "heldout_times", every=1, render_steps_per_cell=render_steps_per_cell)
        record.update(holdout_times=holdout_times, heldout_times_psnr=held["psnr"],
                      heldout_times_ssim=held["ssim"], heldout_times_images=held["num_images"],
                      heldout_per_image=held["per_image"])
    return record


def rescore_one(args: argparse.Namespace, model: str, scene: str) -> dict:
    """Score the run of the ``--rescore`` record again (no training), as its record did; returns the new record:
    the old one's training figures with today's scores."""
    source_path = result_path(model, scene, args.rescore)
    if not source_path.exists():
        raise SystemExit(f"error: no record {source_path.relative_to(ROOT)} to rescore")
    source = json.loads(source_path.read_text())
    run = ROOT / source["run"]
    if not (run / "checkpoint.pt").exists():
        raise SystemExit(f"error: the run {source['run']} of {source_path.name} is gone; nothing to rescore")
    start = time.perf_counter()
    kept = {k: v for k, v in source.items() if k not in ("also_scored", "heldout_per_image")}
    return {**kept, "cpu": cpu_record(), "tag": args.tag, "rescored_from": args.rescore,
            **scores(run, scene, source["split"], source.get("every", 1), source.get("holdout_times", 0),
                     args.render_steps_per_cell),
            "rescore_seconds": round(time.perf_counter() - start, 1), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "plane_kernel": fused.kernel_name()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="fastdyn", help="comma-separated: fastdyn, fastdef, tnerf, dnerf, fast")
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--minutes", type=float, default=15.0)
    parser.add_argument("--preset", default=None)
    parser.add_argument("--every", type=int, default=1, help="render every k-th view of the split (1: all 20)")
    parser.add_argument("--downscale", type=int, default=1, help="1 = 400x400")
    parser.add_argument("--split", default="test", choices=("test", "val"),
                        help="the split scored: test for the headline, val to screen a setting (docs/TUNING.md)")
    parser.add_argument("--holdout-times", type=int, default=0, help="also score every k-th training time, held out")
    parser.add_argument("--overrides", default="", help='JSON model overrides, e.g. \'{"time_resolution": 16}\'')
    parser.add_argument("--train-overrides", default="",
                        help='JSON TrainConfig values, e.g. \'{"random_background": false}\'')
    parser.add_argument("--tag", default="", help="suffix of the result file (ablations, variants)")
    parser.add_argument("--ablations", nargs="?", const="all", default=None, metavar="TAGS",
                        help="run fastdyn's ablations (ABLATIONS; all, or comma-separated tags) instead")
    parser.add_argument("--force", action="store_true", help="rerun pairs that already have a result")
    parser.add_argument("--rescore", default=None, metavar="TAG",
                        help="train nothing: score the runs of the TAG records again with today's render settings")
    parser.add_argument("--render-steps-per-cell", type=float, default=None, metavar="S",
                        help="with --rescore: render at S steps a grid cell instead of the runs' setting")
    parser.add_argument("--single", nargs=2, metavar=("MODEL", "SCENE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.single:
        model, scene = args.single
        record = rescore_one(args, model, scene) if args.rescore is not None else run_one(args, model, scene)
        atomic_write_json(result_path(model, scene, args.tag), record)
        print(json.dumps({k: v for k, v in record.items() if k not in ("psnr_curve", "per_image",
                                                                         "heldout_per_image")}, indent=2))
        return
    RESULTS.mkdir(parents=True, exist_ok=True)
    passthrough = _without_options(sys.argv[1:], flags=("--force",), valued=("--ablations",))
    jobs = [(model, {"--tag": args.tag}) for model in args.models.split(",")]
    if args.ablations:
        tags = list(ABLATIONS) if args.ablations == "all" else args.ablations.split(",")
        unknown = [tag for tag in tags if tag not in ABLATIONS]
        if unknown:
            raise SystemExit(f"error: unknown ablation {', '.join(unknown)}; choose from {', '.join(ABLATIONS)}")
        jobs = [(ABLATIONS[tag][0], {"--tag": tag, "--overrides": json.dumps(ABLATIONS[tag][1]),
                                     "--train-overrides": json.dumps(ABLATIONS[tag][2])}) for tag in tags]
    for scene in args.scenes.split(","):
        if not (DNERF / scene).exists():
            raise SystemExit(f"error: no D-NeRF scene {scene!r} under {DNERF}")
        for model, extra in jobs:
            path = result_path(model, scene, extra["--tag"])
            if path.exists() and not args.force:
                print(f"skip {model} {scene}: {path.name} exists (--force reruns)")
                continue
            what = f"rescoring {args.rescore}" if args.rescore is not None else f"{args.minutes:g} min"
            print(f"== {model} {extra['--tag']} on {scene} ({what})", flush=True)
            options = [item for key, value in extra.items() for item in (key, value)]
            subprocess.run([sys.executable, __file__, *passthrough, *options, "--single", model, scene], check=True)


if __name__ == "__main__":
    main()
