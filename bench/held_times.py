"""Benchmark (a validation probe): a dynamic run's views at times beyond its training frames, rendered at the
nearest trained time (``eval --hold-times``, ``pipeline.loaded_run.held_time``) or at their own time, the field
left to extrapolate (eval's default) -> bench/results/decomposition/held_times_<model>_<tag>.json.

Why: by the LLFF convention a video's every 8th frame is a test frame, so the synthetic video's last frame (47 of
48) is one, one frame past the last trained time; the decomposition's masks missed the sphere there entirely
(session 31's records: 0 of its 91 pixels on both seeds). This probe never looks at that frame. It trains on the
same video with every 7th training frame held out and the first and last training frames as well
(``--holdout-ends``), so that two of the held-out frames lie one frame beyond the trained times, as the test's
last frame does, and scores that split both ways from the same weights: the difference is the rendering rule
alone, not two trainings' spread.

    .venv/bin/python bench/held_times.py --model decomp --seeds 0 1 --steps 2000 --tag s40
    .venv/bin/python bench/held_times.py --model fastdyn --seeds 0 --steps 2000 --tag s40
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
from bench.decomposition import DOWNSCALE, RESULTS, WORK, synthetic_video  # noqa: E402
from pipeline.evaluate import evaluate, pooled_mask  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.metrics import pooled_psnr  # noqa: E402
from pipeline.train import TrainConfig, train  # noqa: E402

HOLDOUT = 7  # bench/decomposition_screen.py's held-out times, with the two ends added
ENTRY_KEYS = ("name", "time", "rendered_time", "psnr", "mse", "static_psnr", "mask_iou", "mask_true_pixels",
              "mask_predicted_pixels", "mask_both_pixels")


def scores(entries: list[dict]) -> dict:
    """Pooled PSNR of the full render (and of the static layer), and the pooled mask IoU, over ``entries``."""
    out = {"images": len(entries), "psnr_pooled": pooled_psnr([e["mse"] for e in entries])}
    if entries and "static_mse" in entries[0]:
        out["static_psnr_pooled"] = pooled_psnr([e["static_mse"] for e in entries])
    if entries and "mask_both_pixels" in entries[0]:
        out["mask_iou"] = pooled_mask(entries)["iou"]
    return out


def scored(metrics: dict, time_range: tuple[float, float]) -> dict:
    """The split's scores over all its frames, the two beyond the trained times (``ends``) and the others."""
    per_image, beyond, inner = metrics["per_image"], [], []
    for entry in per_image:
        (inner if time_range[0] <= entry["time"] <= time_range[1] else beyond).append(entry)
    return {"all": scores(per_image), "ends": scores(beyond), "inner": scores(inner),
            "per_image": [{k: e[k] for k in ENTRY_KEYS if k in e} for e in per_image]}


def probe(model: str, seed: int, steps: int, tag: str) -> dict:
    run = WORK / f"held_times_{model}_seed{seed}_{tag}"
    start = time.perf_counter()
    summary = train(TrainConfig(data=str(synthetic_video()), model=model, downscale=DOWNSCALE, steps=steps,
                                holdout_times=HOLDOUT, holdout_ends=True, seed=seed), run, overwrite=True,
                    show_progress=False)
    seconds = time.perf_counter() - start
    held = evaluate(run, "heldout_times", show_progress=False, hold_times=True)
    time_range = tuple(held["times_held_to"])
    free = evaluate(run, "heldout_times", show_progress=False)
    return {"seed": seed, "steps": summary["step"], "train_wall_seconds": round(seconds, 1),
            "trained_times": list(time_range), "held": scored(held, time_range),
            "extrapolated": scored(free, time_range)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="decomp", choices=["decomp", "fastdyn"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--tag", default="probe")
    args = parser.parse_args()
    record = {"cpu": cpu_record(), "model": args.model, "video": "synthetic", "split": "heldout_times",
              "holdout_times": HOLDOUT, "holdout_ends": True, "runs": []}
    path = RESULTS / f"held_times_{args.model}_{args.tag}.json"
    for seed in args.seeds:
        record["runs"].append(probe(args.model, seed, args.steps, args.tag))
        atomic_write_json(path, record)
        run = record["runs"][-1]
        print(json.dumps({"seed": seed, "steps": run["steps"], **{
            f"{rule}_{part}": run[rule][part] for rule in ("held", "extrapolated") for part in ("ends", "inner")}}),
            flush=True)


if __name__ == "__main__":
    main()
