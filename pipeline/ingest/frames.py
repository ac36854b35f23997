"""Frames out of a video or an image folder for structure from motion: about ``max_frames`` spread evenly in
time, the sharpest of each stretch (variance of the Laplacian, so motion-blurred frames are passed over),
near-duplicates of the previous kept frame dropped (a camera that paused adds nothing but matching time),
resized for SfM.

Videos are streamed twice (a scan that keeps only a sharpness score and a 64-pixel thumbnail per frame, then a
decode of the chosen frames), so a long 4K clip never sits in memory. Selection is pure functions over arrays.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.errors import InputError
from pipeline.progress import progress

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
THUMB_SIZE = 64


@dataclass(frozen=True)
class FrameScan:
    scores: np.ndarray  # [N] sharpness of every candidate frame
    thumbs: list[np.ndarray]  # [N] grey float32 thumbnails, long side THUMB_SIZE
    indices: list[int]  # [N] the candidates' frame numbers in the source (every `stride`-th for videos)
    num_source_frames: int  # frames in the whole video or folder (decoded ones, for a video)
    container_frames: int | None  # the frame count a video's container claims (None: a folder, or not stated)
    fps: float | None  # None for an image folder
    width: int
    height: int


def list_images(folder: Path) -> list[Path]:
    """The folder's images in name order; one-line error when there are none."""
    images = sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"{folder} contains no images ({', '.join(IMAGE_SUFFIXES)})")
    return images


def _open_video(path: Path):
    import os

    import cv2

    # FFmpeg prints its own lines about broken files on stderr; the errors become ours (one line, with numbers).
    # Read by OpenCV when it opens a file; a user's own setting wins.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    if not path.is_file():
        raise InputError(f"video not found: {path}")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError(f"cannot open {path} as a video; use an mp4, mov or avi that FFmpeg can decode")
    return capture


def video_fps(path: Path) -> float:
    import cv2

    capture = _open_video(Path(path))
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    capture.release()
    return fps if fps > 0 else 30.0


def frame_count_estimate(source: Path) -> int | None:
    """Frames in a folder, or the container's frame count for a video (an estimate: it can be off by a few)."""
    import cv2

    source = Path(source)
    if source.is_dir():
        return len(list_images(source))
    capture = _open_video(source)
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    capture.release()
    return count if count > 0 else None


def iter_frames(source: Path, wanted: set[int] | None = None, stride: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame number, RGB uint8 [H, W, 3])`` for the frames of a video or an image folder, in order; only the
    ``wanted`` ones (and only every ``stride``-th) are decoded (a video still steps over the others)."""
    import cv2

    source = Path(source)
    if source.is_dir():
        from pipeline.data.images import read_rgb8

        for i, path in enumerate(list_images(source)):
            if (wanted is None or i in wanted) and i % stride == 0:
                yield i, read_rgb8(path)
        return
    capture = _open_video(source)
    try:
        index = 0
        while capture.grab():
            if (wanted is None or index in wanted) and index % stride == 0:
                ok, bgr = capture.retrieve()
                if not ok:
                    raise InputError(f"{source}: frame {index} cannot be decoded; the file may be truncated")
                yield index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image: high for crisp detail, low for blur."""
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def thumbnail(image: np.ndarray) -> np.ndarray:
    """Grey float32 thumbnail with long side ``THUMB_SIZE``, for comparing frames."""
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    scale = THUMB_SIZE / max(grey.shape)
    size = (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale)))
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32)


def scan_frames(source: Path, stride: int = 1, show_progress: bool = True) -> FrameScan:
    """Score every ``stride``-th frame of ``source`` (video file or image folder) without keeping it."""
    source = Path(source)
    if stride < 1:
        raise InputError(f"frame stride must be at least 1, got {stride}")
    fps = None if source.is_dir() else video_fps(source)
    scores, thumbs, indices, size = [], [], [], None
    total = frame_count_estimate(source)
    frames = iter_frames(source, stride=stride)  # frames between the strides are stepped over, not decoded
    for index, image in progress(frames, f"frames: scan {source.name}", enabled=show_progress,
                                 total=None if total is None else -(-total // stride)):
        if size is None:
            size = image.shape[:2]
        elif image.shape[:2] != size:
            raise InputError(f"{source}: frame {index} is {image.shape[1]}x{image.shape[0]} but the first is "
                             f"{size[1]}x{size[0]}; all frames must share one camera and size")
        scores.append(sharpness(image))
        thumbs.append(thumbnail(image))
        indices.append(index)
    if not indices:
        raise InputError(f"{source} has no decodable frames")
    if source.is_dir():
        count = total
    else:  # the frames after the last decoded one count too: they stretch the clip's time
        count = indices[-1] + 1 if stride == 1 else _count_video_frames(source, indices[-1] + 1)
    container = None if source.is_dir() else total
    return FrameScan(np.array(scores), thumbs, indices, count, container, fps, int(size[1]), int(size[0]))


def decode_outcome(decoded: int, container: int | None, source: Path, fail_below: float = 0.5,
                   warn_below: float = 0.97, slack: int = 2) -> list[str]:
    """A warning when fewer frames decode than the container claims (a truncated or damaged file; containers
    are often off by a frame or two, hence ``slack`` frames and ``warn_below``), InputError when most of the clip
    is missing."""
    if not container or container - decoded <= slack:
        return []
    fraction = decoded / container
    message = (f"only {decoded} of the {container} frames that {Path(source).name} claims could be decoded "
               f"({fraction:.0%}); the file is probably truncated or damaged")
    if fraction < fail_below:
        raise InputError(f"{message}: re-export or re-copy the video")
    if fraction < warn_below:
        return [f"{message}; the clip's times span the decoded frames only"]
    return []


def _count_video_frames(path: Path, at_least: int) -> int:
    """Exact frame count of a video (the container's figure can be off): step through without decoding."""
    capture = _open_video(path)
    count = 0
    while capture.grab():
        count += 1
    capture.release()
    return max(count, at_least)


def pick_sharpest(scores: np.ndarray, count: int) -> list[int]:
    """Split ``scores [N]`` into ``count`` equal stretches of time and keep the sharpest frame of each, so the
    choice is relative to a frame's neighbours (a dim or textureless stretch still gets its frame)."""
    n = len(scores)
    if count >= n:
        return list(range(n))
    edges = np.linspace(0, n, count + 1).round().astype(int)
    return [int(lo + np.argmax(scores[lo:hi])) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]


def drop_near_duplicates(thumbs: list[np.ndarray], positions: list[int], threshold: float = 0.3) -> list[int]:
    """Drop a frame whose mean absolute thumbnail difference (grey, 0..255) to the last kept one is below
    ``threshold``: the camera did not move between them."""
    kept = positions[:1]
    for i in positions[1:]:
        if float(np.abs(thumbs[i] - thumbs[kept[-1]]).mean()) >= threshold:
            kept.append(i)
    return kept


def select_frames(scores: np.ndarray, thumbs: list[np.ndarray], max_frames: int,
                  duplicate_threshold: float = 0.3) -> list[int]:
    """Positions (into ``scores``) of the frames to keep, in time order."""
    if max_frames < 2:
        raise InputError(f"--max-frames must be at least 2, got {max_frames}")
    return drop_near_duplicates(thumbs, pick_sharpest(scores, max_frames), duplicate_threshold)


def resize_long_side(image: np.ndarray, max_size: int) -> np.ndarray:
    """Downscale (never upscale) so the longer side is at most ``max_size`` pixels."""
    import cv2

    h, w = image.shape[:2]
    scale = max_size / max(h, w)
    if scale >= 1:
        return image
    return cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
