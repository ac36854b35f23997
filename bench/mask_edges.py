"""Diagnostic: where the decomposition's mask misses the moving sphere -> bench/results/decomposition/
mask_edges[_TAG].json.

``vidnerf eval`` scores the mask at the rendered size, where a pixel is true when at least half of the dataset's
pixels under it are the moving object (``pipeline.data.references``). For each evaluated ``decomp`` run this
reads the mask images eval wrote (the dynamic share of each pixel's opacity, 8 bits) and the dataset's own
``masks/`` at their full size, and counts, by how many of the full-size pixels under a rendered pixel are true
(its coverage, 0 to s*s at a downscale of s): the pixels, how many the mask predicts (share above the threshold)
and their median share. It also splits the pooled IoU into the frames where the mask finds the sphere and the
others. A mask that sits inside the silhouette predicts the fully covered pixels and few of the partly covered.

    .venv/bin/python bench/mask_edges.py runs/bench_decomposition/screen_base_s37 --split heldout_times
"""

from __future__ import annotations

import argparse
import json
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
from pipeline.data.images import read_image  # noqa: E402
from pipeline.data.references import LayerReferences, object_mask  # noqa: E402
from pipeline.evaluate import DEFAULT_MASK_THRESHOLD  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.metrics import iou_and_f1, mask_scores  # noqa: E402
from pipeline.train_config import read_run_config  # noqa: E402


def coverage_counts(truth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Int ``[height, width]``: how many of the full-size mask's pixels under each rendered pixel are true.

    ``truth``: bool ``[H, W]`` with H and W whole multiples of ``height`` and ``width`` (a downscale of s
    puts s*s full-size pixels under each rendered one)."""
    s_y, s_x = truth.shape[0] // height, truth.shape[1] // width
    if (s_y * height, s_x * width) != truth.shape or s_y != s_x:
        raise InputError(f"a {truth.shape[1]}x{truth.shape[0]} mask is not a whole downscale of the rendered "
                         f"{width}x{height}: score a run trained at an integer downscale")
    return truth.reshape(height, s_y, width, s_x).sum(axis=(1, 3))


def edge_table(shares: list[np.ndarray], coverages: list[np.ndarray], cells: int, threshold: float) -> list[dict]:
    """Per coverage 0..cells, over all frames: pixels, predicted (share above ``threshold``), median share."""
    share, coverage = np.concatenate([s.ravel() for s in shares]), np.concatenate([c.ravel() for c in coverages])
    rows = []
    for k in range(cells + 1):
        at = share[coverage == k]
        rows.append({"coverage": k, "of": cells, "truth": bool(k * 2 >= cells), "pixels": int(at.size),
                     "predicted": int((at > threshold).sum()),
                     "median_share": round(float(np.median(at)), 3) if at.size else None})
    return rows


def run_edges(run: Path, split: str) -> dict:
    config = read_run_config(run)
    references = LayerReferences.find(Path(config.data))
    files = sorted((run / "eval" / split).glob("*_mask.png"))
    if not files:
        raise InputError(f"{run} has no mask images under eval/{split}: run vidnerf eval {run} --split {split}")
    metrics = run / "eval" / split / "metrics.json"
    threshold = json.loads(metrics.read_text()).get("mask_threshold", DEFAULT_MASK_THRESHOLD) \
        if metrics.is_file() else DEFAULT_MASK_THRESHOLD
    shares, coverages, frames = [], [], []
    cells = None
    for path in files:
        name = path.name.removesuffix("_mask.png")
        share = iio.imread(path)[..., 0].astype(np.float32) / 255
        reference = references.path("mask", name)
        if reference is None:
            continue
        truth = object_mask(read_image(reference, "mask reference"))
        coverage = coverage_counts(truth, *share.shape)
        cells = (truth.shape[0] // share.shape[0]) ** 2
        shares.append(share)
        coverages.append(coverage)
        scores = mask_scores(torch.from_numpy(share > threshold), torch.from_numpy(coverage * 2 >= cells))
        frames.append({"name": name, **{k: scores[k] for k in ("true_pixels", "predicted_pixels", "both_pixels")}})
    if not frames:
        raise InputError(f"no frame of {run}/eval/{split} has a mask beside its dataset {config.data}")
    found, missed = [], []
    for frame in frames:
        (found if frame["both_pixels"] * 2 >= frame["true_pixels"] else missed).append(frame)

    def pooled(group: list[dict]) -> float | None:
        if not group:
            return None
        return round(iou_and_f1(*(float(sum(f[k] for f in group)) for k in
                                  ("both_pixels", "true_pixels", "predicted_pixels")))["iou"], 4)

    return {"run": str(run), "split": split, "threshold": threshold, "frames": frames,
            "iou_pooled": pooled(frames), "iou_frames_found": pooled(found), "iou_frames_missed": pooled(missed),
            "frames_missed": [f["name"] for f in missed],
            "by_coverage": edge_table(shares, coverages, cells, threshold)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--split", default="heldout_times")
    parser.add_argument("--tag", default="", help="a suffix of the record's name")
    args = parser.parse_args()
    try:
        records = [run_edges(run, args.split) for run in sorted(args.runs)]
    except InputError as error:
        raise SystemExit(f"error: {error}") from None
    for record in records:
        cover = " ".join(f"{r['coverage']}/{r['of']}:{r['predicted']}/{r['pixels']}@{r['median_share']}"
                         for r in record["by_coverage"] if r["coverage"])
        print(Path(record["run"]).name, f"IoU {record['iou_pooled']} (found {record['iou_frames_found']}, "
              f"missed {record['frames_missed']})", cover)
    name = "mask_edges" + (f"_{args.tag}" if args.tag else "")
    atomic_write_json(RESULTS / f"{name}.json", {"cpu": cpu_record(), "split": args.split, "runs": records})


if __name__ == "__main__":
    main()
