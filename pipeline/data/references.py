"""Ground truth of a static/dynamic decomposition beside a dataset: ``masks/`` (non-zero = the moving object,
as ``vidnerf ingest --masks`` reads them) and ``static/`` (each frame without what moves), named like the
dataset's images or by frame number (``vidnerf synth`` writes both for its dynamic video).

References are resized to the rendered size as the dataset's images are (area average); a mask is the moving
object where at least half of a downscaled pixel was.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipeline.data.images import frame_keys, index_by_frame, read_image

FOLDERS = {"mask": "masks", "static": "static"}


def object_mask(raw: np.ndarray) -> np.ndarray:
    """Bool ``[H, W]`` of a mask file's pixels ``[H, W]`` or ``[H, W, C]``: non-zero in any channel is the moving
    object (as ``vidnerf ingest --masks`` reads them), at the file's own size."""
    return (raw.max(axis=-1) if raw.ndim == 3 else raw) > 0


@dataclass(frozen=True)
class LayerReferences:
    """The reference files of a dataset's decomposition by kind, and why a kind is missing."""
    files: dict[str, dict[str, Path]]  # kind ("mask", "static") -> index_by_frame of its folder
    missing: dict[str, str]  # kind -> the reason it is not scored

    @classmethod
    def find(cls, root: Path) -> "LayerReferences":
        folder = Path(root) if Path(root).is_dir() else Path(root).parent
        files, missing = {}, {}
        for kind, name in FOLDERS.items():
            if (folder / name).is_dir():
                files[kind] = index_by_frame(folder / name)
            else:
                missing[kind] = f"the dataset has no {name}/ folder beside its images"
        return cls(files, missing)

    def path(self, kind: str, name: str) -> Path | None:
        index = self.files.get(kind, {})
        return next((index[k] for k in frame_keys(name) if k in index), None)

    def load(self, kind: str, name: str, width: int, height: int) -> Tensor | None:
        """``mask``: bool ``[H, W]``; ``static``: float RGB ``[H, W, 3]`` in [0, 1]; None without a file."""
        import cv2

        path = self.path(kind, name)
        if path is None:
            return None
        raw = read_image(path, f"{kind} reference")
        if kind == "mask":
            image = object_mask(raw).astype(np.float32)
        else:
            image = raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0)
            image = np.repeat(image[..., None], 3, axis=-1) if image.ndim == 2 else image
        image = image[..., :3] if image.ndim == 3 else image
        if image.shape[:2] != (height, width):
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        tensor = torch.from_numpy(np.ascontiguousarray(image))
        if kind == "mask":
            return tensor >= 0.5
        return torch.round(tensor.clamp(0, 1) * 255) / 255  # 8 bits, as the dataset's downscaled images
