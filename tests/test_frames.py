"""Frame selection for ingestion: blurred frames passed over, paused stretches thinned, even coverage in time."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geometry import InputError
from pipeline.ingest.frames import (
    drop_near_duplicates,
    iter_frames,
    pick_sharpest,
    resize_long_side,
    scan_frames,
    select_frames,
    sharpness,
    thumbnail,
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
    scores = np.array([sharpness(f) for f in frames])
    chosen = select_frames(scores, [thumbnail(f) for f in frames], max_frames=20)
    assert not set(chosen) & blurred
    assert chosen == sorted(chosen) and len(chosen) == len(set(chosen))
    assert sum(i >= 30 for i in chosen) == 1  # the pause contributes one frame
    assert chosen[0] <= 2 and max(np.diff(chosen[: sum(i < 30 for i in chosen)])) <= 4  # spread evenly in time


def test_near_duplicates_are_measured_against_the_last_kept_frame():
    thumbs = [thumbnail(f) for f in (_textured(0), _textured(0), _textured(1), _textured(8))]
    assert drop_near_duplicates(thumbs, [0, 1, 2, 3], threshold=0.3) == [0, 2, 3]
    # frame 2 moved one pixel from frame 0: a duplicate under a loose threshold, and then frame 3 is compared
    # with frame 0 (the last kept), not with the dropped frame 2
    loose = float(np.abs(thumbs[2] - thumbs[0]).mean()) + 1e-3
    assert drop_near_duplicates(thumbs, [0, 1, 2, 3], threshold=loose) == [0, 3]


def test_resize_long_side_never_upscales():
    image = np.zeros((720, 1296, 3), np.uint8)
    assert resize_long_side(image, 640).shape == (356, 640, 3)
    assert resize_long_side(image, 2000).shape == image.shape


def test_video_scan_round_trip_and_bad_inputs(tmp_path):
    import imageio.v3 as iio

    frames = np.stack([_textured(3 * i) for i in range(12)])
    iio.imwrite(tmp_path / "clip.mp4", frames, fps=12, codec="libx264", macro_block_size=1)
    scan = scan_frames(tmp_path / "clip.mp4", stride=5, show_progress=False)
    assert scan.indices == [0, 5, 10] and scan.num_source_frames == 12
    assert scan.fps == pytest.approx(12) and (scan.width, scan.height) == (96, 96)
    decoded = dict(iter_frames(tmp_path / "clip.mp4", wanted={3, 7}))
    assert sorted(decoded) == [3, 7] and decoded[7].shape == (96, 96, 3)
    errors = [np.abs(decoded[7].astype(float) - frame).mean() for frame in frames]
    assert int(np.argmin(errors)) == 7 and errors[7] < 0.5 * sorted(errors)[1]  # lossy codec, but frame 7
    with pytest.raises(InputError, match="not found"):
        scan_frames(tmp_path / "missing.mp4", show_progress=False)
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(InputError, match="junk.mp4"):
        scan_frames(tmp_path / "junk.mp4", show_progress=False)
    with pytest.raises(InputError, match="max-frames"):
        select_frames(scan.scores, scan.thumbs, max_frames=1)


def test_image_folder_scan_refuses_mixed_sizes(tmp_path):
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "a.png", _textured(0))
    iio.imwrite(tmp_path / "b.png", _textured(0, size=64))
    with pytest.raises(InputError, match="share one camera"):
        scan_frames(tmp_path, show_progress=False)
    with pytest.raises(InputError, match="no images"):
        scan_frames(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else None, show_progress=False)
