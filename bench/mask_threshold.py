"""Diagnostic: the decomposition's mask IoU at other thresholds than the one it is scored at -> bench/results/
decomposition/mask_threshold.json.

``vidnerf eval`` scores the dynamic mask (the dynamic share of each pixel's opacity) above ``mask_threshold``
(0.5). For each evaluated ``decomp`` run it reads the mask images eval wrote for a split (8 bits, so thresholds
to 1/255) and the dataset's ``masks/`` (resized as eval resizes them), and records the IoU pooled over the
split's pixels at each threshold: whether the masks miss the sphere's pixels for want of a lower threshold (they
would gain there) or because the dynamic field does not hold them.

    .venv/bin/python bench/mask_threshold.py --split heldout_times runs/bench_decomposition/screen_base_*2.5min_s3*
    .venv/bin/python bench/mask_threshold.py runs/bench_decomposition/screen_*_s46 --tag s46  # -> mask_threshold_s46.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from bench.decomposition import RESULTS  # noqa: E402
from geometry.errors import InputError  # noqa: E402
from pipeline.data.references import LayerReferences  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.metrics import iou_and_f1, mask_scores  # noqa: E402
from pipeline.train_config import read_run_config  # noqa: E402

THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def pooled_iou_by_threshold(run: Path, split: str, thresholds: tuple[float, ...]) -> dict:
    """The run's mask IoU pooled over ``split``'s evaluated frames at each of ``thresholds``, and the frames."""
    references = LayerReferences.find(Path(read_run_config(run).data))
    files = sorted((run / "eval" / split).glob("*_mask.png"))
    if not files:
        raise InputError(f"{run} has no mask images under eval/{split}: run vidnerf eval {run} --split {split}")
    counts = np.zeros((len(thresholds), 3))  # per threshold: pixels in both masks, in the truth, predicted
    for path in files:
        soft = torch.from_numpy(iio.imread(path)[..., 0].astype(np.float32) / 255)
        truth = references.load("mask", path.name.removesuffix("_mask.png"), soft.shape[1], soft.shape[0])
        for row, threshold in zip(counts, thresholds):
            scores = mask_scores(soft > threshold, truth)
            row += [scores["both_pixels"], scores["true_pixels"], scores["predicted_pixels"]]
    iou = {f"{t:g}": iou_and_f1(*row)["iou"] for t, row in zip(thresholds, counts)}
    return {"run": str(run), "frames": len(files), "iou": iou, "best": max(iou, key=iou.get)}

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--split", default="heldout_times")
    parser.add_argument("--tag", default="", help="a suffix of the record's name (mask_threshold_<tag>.json), so a "
                        "later session's runs do not replace an earlier record")
    args = parser.parse_args()
    try:
        records = [pooled_iou_by_threshold(run, args.split, THRESHOLDS) for run in sorted(args.runs)]
    except InputError as error:
        raise SystemExit(f"error: {error}") from None
    for record in records:
        print(Path(record["run"]).name, record["best"], " ".join(f"{k}:{v:.3f}" for k, v in record["iou"].items()))
    name = f"mask_threshold_{args.tag}.json" if args.tag else "mask_threshold.json"
    atomic_write_json(RESULTS / name, {"cpu": cpu_record(), "split": args.split, "thresholds": list(THRESHOLDS),
                                       "runs": records})


if __name__ == "__main__":
    main()
