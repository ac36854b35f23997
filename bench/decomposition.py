"""Benchmark of the static/dynamic decomposition (issue 24) -> bench/results/decomposition/<case>.json.

Cases (each skipped when its result file exists; ``--force`` reruns):
- ``synthetic_<variant>``: the demo's synthetic video (48 frames, 320x240, trained at 160x120 on its exact
  cameras) for ``--minutes`` of training; eval of the test frames (every 8th: novel views at novel times) with
  mask IoU/F1 against ``masks/`` and the static layer against ``static/``. Variants: ``decomp`` (the default
  preset), ablations of the entropy (weights 0, skew 1), of the robust static field (off, with the area and
  persistence weights it had before: the previous preset), the shadow preset, and ``fastdyn`` whose space-only
  render is the naive static layer. ``decomp`` is also exported (TSDF mesh of the static layer) and the mesh
  scored by its Chamfer distance to the true surfaces.
- ``cat_decomp`` / ``cat_fastdyn``: ``../shared/data/videos/cat.mp4`` ingested, trained ``--cat-minutes``,
  evaluated; the decomposition exported (mesh, points, dynamic point clouds).
- ``lego_export``: lego at 400x400 trained with ``fast`` for ``--lego-minutes`` (scored on every 8th test view),
  exported (mesh and points from all 100 training views), timed.

    .venv/bin/python bench/decomposition.py                       # everything (about 80 minutes)
    .venv/bin/python bench/decomposition.py --cases synthetic_decomp synthetic_fastdyn --minutes 5
    .venv/bin/python bench/decomposition.py --cases synthetic_decomp --seed 1   # -> synthetic_decomp_seed1.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from pipeline.data.synthetic import (  # noqa: E402
    SCENE_AABB,
    SyntheticConfig,
    render_synthetic_video,
    static_surface_distance,
    visible_static_points,
    write_synthetic_video,
)
from pipeline.evaluate import evaluate  # noqa: E402
from pipeline.export import ExportConfig, export, surface_chamfer  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.train import TrainConfig, train  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "decomposition"
WORK = ROOT / "runs" / "bench_decomposition"
SHARED = ROOT / ".." / "shared" / "data"
VIDEO = SyntheticConfig(num_frames=48, width=320, height=240, dynamic=True)  # the demo's video
DOWNSCALE = 2  # trained and scored at 160x120
# variant -> (model, preset, model overrides)
VARIANTS = {
    "decomp": ("decomp", None, {}),
    "entropy0": ("decomp", None, {"entropy_weight": 0.0, "mask_entropy_weight": 0.0}),
    "skew1": ("decomp", None, {"entropy_skew": 1.0}),
    # the preset before the robust static field (screening run L, docs/experiments.md)
    "robust0": ("decomp", None, {"robust_static": 0.0, "dynamic_area_weight": 1e-3, "persistence_weight": 0.0}),
    "shadow": ("decomp", "shadow", {}),
    "fastdyn": ("fastdyn", None, {}),
}
# the headline cases first, the ablations last
CASES = ["synthetic_decomp", "synthetic_fastdyn", "cat_decomp", "cat_fastdyn", "lego_export"] + \
    [f"synthetic_{v}" for v in VARIANTS if v not in ("decomp", "fastdyn")]


def synthetic_video() -> Path:
    folder = WORK / "synthetic"
    if not (folder / "transforms.json").is_file():
        write_synthetic_video(render_synthetic_video(VIDEO, show_progress=False), folder, overwrite=True)
    return folder


def train_and_eval(data: Path, run: Path, model: str, preset, overrides: dict, minutes: float, downscale: int,
                   split: str = "test", every: int = 1, seed: int = 0) -> dict:
    start = time.perf_counter()
    summary = train(TrainConfig(data=str(data), model=model, preset=preset, model_overrides=overrides,
                                downscale=downscale, max_minutes=minutes, steps=1_000_000, seed=seed), run,
                    overwrite=True, show_progress=False)
    trained = time.perf_counter() - start
    metrics = evaluate(run, split, every, show_progress=False)
    resolved = json.loads((run / "config.json").read_text())["model"]["resolved"]
    return {"train": summary, "resolved": resolved, "train_wall_seconds": round(trained, 1),
            "metrics": {k: v for k, v in metrics.items() if k != "protocol"}}


def seed_suffix(seed: int) -> str:
    """What a run's folder and record add to their case's name for another seed than 0 (the headline's)."""
    return f"_seed{seed}" if seed else ""


def synthetic_case(variant: str, minutes: float, seed: int = 0) -> dict:
    model, preset, overrides = VARIANTS[variant]
    data = synthetic_video()
    run = WORK / f"synthetic_{variant}{seed_suffix(seed)}"
    record = {"case": f"synthetic_{variant}", "model": model, "preset": preset, "overrides": overrides,
              "minutes": minutes, "seed": seed, "video": {"frames": VIDEO.num_frames, "size": [
                  VIDEO.width // DOWNSCALE, VIDEO.height // DOWNSCALE]},
              **train_and_eval(data, run, model, preset, overrides, minutes, DOWNSCALE, seed=seed)}
    if variant == "decomp":  # the static layer as a mesh, scored against the generator's surfaces
        record["export"] = static_mesh_chamfer(run, WORK / f"synthetic_decomp{seed_suffix(seed)}_export",
                                               ("mesh", "points", "dynamic", "cameras"))
    return record


def static_mesh_chamfer(run: Path, out: Path, what: tuple[str, ...] = ("mesh",)) -> dict:
    """Export ``what`` of a run on the synthetic video (its training cameras only) and score the static mesh by
    its Chamfer distance to the generator's visible static surfaces, also as a share of the scene's extent."""
    import open3d as o3d

    summary = export(run, out, ExportConfig(what=what), overwrite=True, show_progress=False)
    video = render_synthetic_video(SyntheticConfig(**{**VIDEO.__dict__}), show_progress=False)
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    extent = max(hi - lo for lo, hi in zip(*SCENE_AABB))
    score = surface_chamfer(mesh, visible_static_points(video, every=4), static_surface_distance)
    return {"summary": summary, "chamfer": score, "extent": extent,
            "chamfer_fraction_of_extent": score["chamfer"] / extent}


def cat_video() -> Path:
    """``../shared/data/videos/cat.mp4`` ingested (once) into the benchmark's work folder."""
    from pipeline.ingest.ingest import IngestConfig, ingest

    data = WORK / "cat_data"
    if not (data / "transforms.json").is_file():
        ingest(SHARED / "videos" / "cat.mp4", data, IngestConfig(), overwrite=True, show_progress=False)
    return data


def cat_case(model: str, minutes: float, export_layers: bool = True) -> dict:
    data = cat_video()
    run = WORK / f"cat_{model}"
    record = {"case": f"cat_{model}", "model": model, "minutes": minutes,
              **train_and_eval(data, run, model, None, {}, minutes, 1)}
    if model == "decomp" and not export_layers:
        record["export_skipped"] = "--cat-no-export"
    elif model == "decomp":
        record["export"] = export(run, WORK / "cat_decomp_export",
                                  ExportConfig(what=("mesh", "points", "dynamic", "cameras"), every=2),
                                  overwrite=True, show_progress=False)
    return record


def lego_case(minutes: float) -> dict:
    run = WORK / "lego_fast"
    data = SHARED / "nerf_synthetic" / "lego"
    record = {"case": "lego_export", "model": "fast", "minutes": minutes,
              **train_and_eval(data, run, "fast", None, {}, minutes, 2, split="test", every=8)}
    start = time.perf_counter()
    record["export"] = export(run, WORK / "lego_export", ExportConfig(what=("mesh", "points")), overwrite=True,
                              show_progress=False)
    record["export_wall_seconds"] = round(time.perf_counter() - start, 1)
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="*", default=CASES, choices=CASES)
    parser.add_argument("--minutes", type=float, default=5.0, help="synthetic cases' training time")
    parser.add_argument("--cat-minutes", type=float, default=10.0)
    parser.add_argument("--lego-minutes", type=float, default=5.0, help="the lego run whose export is timed")
    parser.add_argument("--cat-no-export", action="store_true",
                        help="cat_decomp without its export (about 20 minutes of rendering on 2 cores)")
    parser.add_argument("--seed", type=int, default=0,
                        help="synthetic cases: train with this seed (records and runs named ..._seed<N>), to see "
                             "how far a seed moves a single run")
    parser.add_argument("--force", action="store_true")
    args = parser.parse_args()
    if args.seed and not all(case.startswith("synthetic_") for case in args.cases):
        parser.error("--seed is for the synthetic cases only")
    RESULTS.mkdir(parents=True, exist_ok=True)
    for case in args.cases:
        path = RESULTS / f"{case}{seed_suffix(args.seed)}.json"
        if path.exists() and not args.force:
            print(f"{case}: done ({path})", flush=True)
            continue
        start = time.perf_counter()
        if case.startswith("synthetic_"):
            record = synthetic_case(case.removeprefix("synthetic_"), args.minutes, args.seed)
        elif case.startswith("cat_"):
            record = cat_case(case.removeprefix("cat_"), args.cat_minutes, not args.cat_no_export)
        else:
            record = lego_case(args.lego_minutes)
        record.update(cpu=cpu_record(), wall_seconds=round(time.perf_counter() - start, 1))
        atomic_write_json(path, json.loads(json.dumps(record, default=str)))
        m = record["metrics"]
        print(f"{case}: PSNR {m['psnr']:.2f} (pooled {m['psnr_pooled']:.2f}), mask IoU {m.get('mask_iou')}, "
              f"static PSNR {m.get('static_psnr')}, {record['wall_seconds']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
