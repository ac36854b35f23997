"""Diagnostic: can two-view epipolar geometry find what moves in the synthetic video? ->
bench/results/decomposition/epipolar_motion.json.

With the cameras known, a static point's optical flow from frame i to frame j lies on its epipolar line; a point
that moves leaves it, unless it moves along the line (then two views cannot tell it from a static point at
another depth). RoDynRF-style motion masks threshold that residual. Here: dense optical flow (OpenCV's DIS)
from each training frame to the frames ``gap`` before and after it, the Sampson distance of each flow vector
to the fundamental matrix of the two known cameras (kornia), the smaller of the two (a pixel occluded in one
neighbour is seen in the other), thresholded, and scored against the true ``masks/`` (pooled IoU), with the
distance's median inside and outside the true mask.

    .venv/bin/python bench/epipolar_motion.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
from kornia.geometry.epipolar import fundamental_from_projections, sampson_epipolar_distance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from bench.decomposition import DOWNSCALE, RESULTS, synthetic_video  # noqa: E402
from pipeline.data.datasets import load_dataset  # noqa: E402
from pipeline.data.references import LayerReferences  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402

GAPS = (1, 2, 3, 5, 8)
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)  # pixels


def main() -> None:
    data = synthetic_video()
    split = load_dataset(data, downscale=DOWNSCALE).split("train")
    order = torch.argsort(split.times).tolist()
    gray = [cv2.cvtColor(split.images[i, ..., :3].numpy(), cv2.COLOR_RGB2GRAY) for i in order]
    cameras = split.cameras[torch.tensor(order)]
    projections = (cameras.K.double() @ cameras.w2c.double()[:, :3, :]).float()  # [N, 3, 4]
    height, width = gray[0].shape
    references = LayerReferences.find(data)
    masks = [references.load("mask", split.names[i], width, height).numpy() for i in order]
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32) + 0.5
    pixels = torch.from_numpy(np.stack([xs, ys], -1).reshape(-1, 2))
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def residual(a: int, b: int) -> np.ndarray:  # [H, W] Sampson distance of frame a's flow to frame b
        moved = pixels + torch.from_numpy(flow.calc(gray[a], gray[b], None).reshape(-1, 2))
        fundamental = fundamental_from_projections(projections[a], projections[b])
        return sampson_epipolar_distance(pixels, moved, fundamental, squared=False).reshape(height, width).numpy()

    records = []
    for gap in GAPS:
        errors = []
        for i in range(len(gray)):
            sides = [residual(i, j) for j in (i - gap, i + gap) if 0 <= j < len(gray)]
            errors.append(np.minimum.reduce(sides))
        inside = np.concatenate([e[m] for e, m in zip(errors, masks)])
        outside = np.concatenate([e[~m] for e, m in zip(errors, masks)])
        record = {"gap": gap, "median_inside": float(np.median(inside)), "median_outside": float(np.median(outside)),
                  "p95_outside": float(np.percentile(outside, 95)), "iou": {}}
        for threshold in THRESHOLDS:
            inter = sum(int(((e > threshold) & m).sum()) for e, m in zip(errors, masks))
            union = sum(int(((e > threshold) | m).sum()) for e, m in zip(errors, masks))
            record["iou"][str(threshold)] = inter / max(union, 1)
        records.append(record)
        print(json.dumps(record), flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_json(RESULTS / "epipolar_motion.json", {
        "data": str(data), "downscale": DOWNSCALE, "frames": len(gray), "flow": "cv2 DIS medium",
        "mask_pixels": int(sum(m.sum() for m in masks)), "by_gap": records, "cpu": cpu_record()})


if __name__ == "__main__":
    main()
