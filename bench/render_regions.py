"""Diagnostic: where in the frame one run's renders lose to another's -> bench/results/decomposition/
render_regions[_TAG].json.

For each evaluated run (``vidnerf eval`` wrote ``eval/SPLIT/<frame>_rgb.png`` and, for ``decomp``,
``<frame>_static_rgb.png``), the PSNR pooled over the split's frames (the mean squared error over all of them)
inside each named rectangle of the frame, against the dataset's own images; and the whole frame's PSNR once
each render is aligned to its image by an affine warp (OpenCV's ECC): what a small camera misregistration
would cost, the part of a gap a per-frame pose correction could win back.

    .venv/bin/python bench/render_regions.py runs/bench_decomposition/cat_decomp runs/bench_decomposition/cat_fastdyn \
        --region wall=0:70,0:368 --region cat=120:420,20:250 --region pillows=150:480,280:368 --tag s47
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from bench.decomposition import RESULTS  # noqa: E402
from geometry.errors import InputError  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.train_config import read_run_config  # noqa: E402

LAYERS = {"full": "_rgb.png", "static": "_static_rgb.png"}
BORDER = 8  # pixels left out at each side of the aligned comparison (the warp's edge)


def parse_region(text: str) -> tuple[str, tuple[slice, slice]]:
    """``name=r0:r1,c0:c1`` (rows, then columns, end excluded) -> (name, its slices)."""
    try:
        name, box = text.split("=")
        rows, cols = (tuple(int(v) for v in part.split(":")) for part in box.split(","))
        return name, (slice(*rows), slice(*cols))
    except ValueError:
        raise InputError(f"--region {text!r} is not name=r0:r1,c0:c1 (rows, then columns)") from None


def aligned(render: np.ndarray, image: np.ndarray) -> np.ndarray:
    """``render`` warped onto ``image`` (both float ``[H, W, 3]`` in [0, 1]) by ECC's best affine map."""
    grey = [cv2.cvtColor(x.astype(np.float32), cv2.COLOR_RGB2GRAY) for x in (image, render)]
    warp = np.eye(2, 3, dtype=np.float32)
    try:
        _, warp = cv2.findTransformECC(grey[0], grey[1], warp, cv2.MOTION_AFFINE,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6), None, 5)
    except cv2.error:  # did not converge: compare as rendered
        return render
    return cv2.warpAffine(render.astype(np.float32), warp, (image.shape[1], image.shape[0]),
                          flags=cv2.INTER_LINEAR + cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)


def psnr(mse: float) -> float:
    return round(float(-10 * np.log10(max(mse, 1e-12))), 3)


def run_regions(run: Path, split: str, regions: dict[str, tuple[slice, slice]]) -> dict:
    data = Path(read_run_config(run).data)
    frames = {Path(f["file_path"]).stem: data / f["file_path"]
              for f in json.loads((data / "transforms.json").read_text())["frames"]}
    renders = sorted(p for p in (run / "eval" / split).glob("*_rgb.png") if p.name.count("_") == 2)
    if not renders:
        raise InputError(f"{run} has no renders under eval/{split}: run vidnerf eval {run} --split {split}")
    sums = {layer: {name: 0.0 for name in [*regions, "all", "all_aligned"]} for layer in LAYERS}
    counted = {layer: 0 for layer in LAYERS}
    for path in renders:
        name = path.name.removesuffix("_rgb.png")
        image = iio.imread(frames[name])[..., :3].astype(np.float32) / 255
        for layer, suffix in LAYERS.items():
            layer_path = path.with_name(name + suffix)
            if not layer_path.is_file():
                continue
            render = iio.imread(layer_path)[..., :3].astype(np.float32) / 255
            if render.shape != image.shape:
                raise InputError(f"{layer_path} is {render.shape[1]}x{render.shape[0]}, its image "
                                 f"{image.shape[1]}x{image.shape[0]}: score a run trained at full size")
            squared = ((render - image) ** 2).mean(-1)
            for region, box in regions.items():
                sums[layer][region] += float(squared[box].mean())
            inner = np.s_[BORDER:-BORDER, BORDER:-BORDER]
            sums[layer]["all"] += float(squared[inner].mean())
            sums[layer]["all_aligned"] += float(((aligned(render, image) - image) ** 2).mean(-1)[inner].mean())
            counted[layer] += 1
    return {"run": str(run), "split": split, "frames": len(renders),
            "psnr_pooled": {layer: {region: psnr(total / counted[layer]) for region, total in values.items()}
                            for layer, values in sums.items() if counted[layer]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--region", action="append", default=[], help="name=r0:r1,c0:c1 (rows, then columns)")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    try:
        regions = dict(parse_region(text) for text in args.region)
        record = {"cpu": cpu_record(), "regions": {name: [[box[0].start, box[0].stop], [box[1].start, box[1].stop]]
                                                    for name, box in regions.items()},
                  "runs": [run_regions(run, args.split, regions) for run in args.runs]}
    except InputError as error:
        sys.exit(f"error: {error}")
    path = RESULTS / f"render_regions{'_' + args.tag if args.tag else ''}.json"
    atomic_write_json(path, record)
    for run in record["runs"]:
        print(run["run"], json.dumps(run["psnr_pooled"]))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
