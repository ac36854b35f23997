"""Frames out of a video for structure from motion: about ``max_frames`` spread evenly in time, the sharpest
of each stretch (variance of the Laplacian, so motion-blurred frames are passed over), near-duplicates of the
previous kept frame dropped (a camera that paused adds nothing but matching time), resized for SfM.

Pure functions over arrays, plus the OpenCV reader; ``vidnerf ingest`` composes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.errors import InputError

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")


@dataclass(frozen=True)
class VideoFrames:
    images: list[np.ndarray]  # RGB uint8 [H, W, 3], every frame of the clip
    fps: float

    @property
    def timestamps(self) -> np.ndarray:  # [N] seconds
        return np.arange(len(self.images)) / self.fps


def read_video(path: Path) -> VideoFrames:
    """Decode every frame of ``path`` with OpenCV (FFmpeg backend); one-line errors for what cannot be read."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"video not found: {path}")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError(f"cannot open {path} as a video; use an mp4, mov or avi that FFmpeg can decode")
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    images = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    capture.release()
    if not images:
        raise InputError(f"{path} has no decodable frames")
    return VideoFrames(images, fps if fps > 0 else 30.0)


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image: high for crisp detail, low for blur."""
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def pick_sharpest(scores: np.ndarray, count: int) -> list[int]:
    """Split ``scores [N]`` into ``count`` equal stretches of time and keep the sharpest frame of each, so the
    choice is relative to a frame's neighbours (a dim or textureless stretch still gets its frame)."""
    n = len(scores)
    if count >= n:
        return list(range(n))
    edges = np.linspace(0, n, count + 1).round().astype(int)
    return [int(lo + np.argmax(scores[lo:hi])) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]


def drop_near_duplicates(images: list[np.ndarray], indices: list[int], threshold: float = 2.0) -> list[int]:
    """Drop a frame whose mean absolute difference to the last kept one (grey, 64 px thumbnails, in 0..255)
    is below ``threshold``: the camera did not move between them."""
    import cv2

    def thumb(i: int) -> np.ndarray:
        grey = cv2.cvtColor(images[i], cv2.COLOR_RGB2GRAY)
        scale = 64 / max(grey.shape)
        size = (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale)))
        return cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32)

    kept = [indices[0]] if indices else []
    last = thumb(indices[0]) if indices else None
    for i in indices[1:]:
        current = thumb(i)
        if float(np.abs(current - last).mean()) >= threshold:
            kept.append(i)
            last = current
    return kept


def resize_long_side(image: np.ndarray, max_size: int) -> np.ndarray:
    """Downscale (never upscale) so the longer side is at most ``max_size`` pixels."""
    import cv2

    h, w = image.shape[:2]
    scale = max_size / max(h, w)
    if scale >= 1:
        return image
    return cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)


def select_frames(images: list[np.ndarray], max_frames: int, duplicate_threshold: float = 2.0) -> list[int]:
    """Indices of the frames to keep, in time order."""
    if max_frames < 2:
        raise InputError(f"--max-frames must be at least 2, got {max_frames}")
    scores = np.array([sharpness(image) for image in images])
    return drop_near_duplicates(images, pick_sharpest(scores, max_frames), duplicate_threshold)
