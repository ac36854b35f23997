"""Frame selection for ingestion: blurred frames passed over, paused stretches thinned, even coverage in time."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geometry import InputError
from pipeline.frames import (
    drop_near_duplicates,
    pick_sharpest,
    read_video,
    resize_long_side,
    select_frames,
    sharpness,
)


def _textured(shift: int, size: int = 96) -> np.ndarray:
    """A random-texture image panned by ``shift`` pixels (a camera sliding sideways)."""
    rng = np.random.default_rng(0)
    texture = (rng.random((size, size * 4, 3)) * 255).astype(np.uint8)
    texture = cv2.GaussianBlur(texture, (0, 0), 1.0)
    return np.ascontiguousarray(texture[:, shift:shift + size])


def test_blur_lowers_sharpness():
    image = _textured(0)
    assert sharpness(cv2.GaussianBlur(image, (0, 0), 3.0)) < 0.2 * sharpness(image)


def test_pick_sharpest_keeps_one_frame_per_stretch_and_avoids_blur():
    scores = np.array([5.0, 9.0, 1.0, 1.0, 8.0, 2.0, 7.0, 7.5, 0.5])
    assert pick_sharpest(scores, 3) == [1, 4, 7]
    assert pick_sharpest(scores, 20) == list(range(9))


def test_select_frames_passes_over_blurred_frames_and_a_pause():
    frames = [_textured(4 * i) for i in range(40)]
    blurred = {5, 6, 17, 18, 29}
    for i in blurred:
        frames[i] = cv2.GaussianBlur(frames[i], (0, 0), 2.5)
    for i in range(30, 40):  # the camera stops: ten identical frames
        frames[i] = frames[30].copy()
    chosen = select_frames(frames, max_frames=20)
    assert not set(chosen) & blurred
    assert chosen == sorted(chosen) and len(chosen) == len(set(chosen))
    assert sum(i >= 30 for i in chosen) == 1  # the pause contributes one frame
    assert chosen[0] <= 2 and max(np.diff(chosen[: sum(i < 30 for i in chosen)])) <= 4  # spread evenly in time


def test_near_duplicates_are_measured_against_the_last_kept_frame():
    frames = [_textured(0), _textured(0), _textured(1), _textured(8)]
    assert drop_near_duplicates(frames, [0, 1, 2, 3], threshold=2.0)[0] == 0
    assert 1 not in drop_near_duplicates(frames, [0, 1, 2, 3], threshold=2.0)


def test_resize_long_side_never_upscales():
    image = np.zeros((720, 1296, 3), np.uint8)
    assert resize_long_side(image, 640).shape == (356, 640, 3)
    assert resize_long_side(image, 2000).shape == image.shape


def test_video_round_trip_and_bad_inputs(tmp_path):
    import imageio.v3 as iio

    frames = np.stack([_textured(3 * i) for i in range(12)])
    iio.imwrite(tmp_path / "clip.mp4", frames, fps=12, codec="libx264", macro_block_size=1)
    video = read_video(tmp_path / "clip.mp4")
    assert len(video.images) == 12 and video.images[0].shape == (96, 96, 3)
    assert video.fps == pytest.approx(12) and video.timestamps[-1] == pytest.approx(11 / 12)
    with pytest.raises(InputError, match="not found"):
        read_video(tmp_path / "missing.mp4")
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(InputError, match="junk.mp4"):
        read_video(tmp_path / "junk.mp4")
    with pytest.raises(InputError, match="max-frames"):
        select_frames(video.images, max_frames=1)
