"""The synthetic video generator's geometry is exact, and the CLI fails cleanly on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from cli.main import main
from geometry import Cameras, RayBundle, opengl_to_opencv_c2w
from pipeline.data.synthetic import STATIC_SPHERES, SyntheticConfig, render_synthetic_video, trace, write_synthetic_video


def _ray(origin, direction) -> RayBundle:
    o = torch.tensor([origin], dtype=torch.float64)
    d = torch.tensor([direction], dtype=torch.float64)
    one = torch.ones(1, 1, dtype=torch.float64)
    return RayBundle(o, d, torch.nn.functional.normalize(d, dim=-1), one * 0, one * 100)


def test_trace_hits_the_top_of_the_central_sphere_and_the_ground_at_known_depths():
    # Central sphere: centre (0, 0, 0.7), radius 0.7 -> top at z = 1.4; from z = 5 straight down, t = 3.6.
    _, t = trace(_ray((0.0, 0.0, 5.0), (0.0, 0.0, -1.0)), STATIC_SPHERES)
    assert float(t) == pytest.approx(3.6)
    # A ray down at (2.5, 2.5) misses every sphere and meets the ground z = 0 at t = 5 / 2 (direction z = -2).
    _, t = trace(_ray((2.5, 2.5, 5.0), (0.0, 0.0, -2.0)), STATIC_SPHERES)
    assert float(t) == pytest.approx(2.5)
    _, t = trace(_ray((0.0, 0.0, 5.0), (0.0, 0.0, 1.0)), STATIC_SPHERES)
    assert torch.isinf(t).all()  # looking up: sky


def test_written_cameras_reproduce_the_rendered_depth_geometry(tmp_path):
    config = SyntheticConfig(num_frames=3, width=32, height=24, dynamic=False)
    video = render_synthetic_video(config, show_progress=False)
    write_synthetic_video(video, tmp_path / "scene")
    meta = json.loads((tmp_path / "scene" / "transforms.json").read_text())
    c2w = opengl_to_opencv_c2w(torch.tensor([f["transform_matrix"] for f in meta["frames"]], dtype=torch.float64))
    cameras = Cameras.from_params(meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], meta["w"], meta["h"], c2w)
    torch.testing.assert_close(cameras.c2w, video.cameras.c2w)
    # a point at the rendered depth of a pixel projects back to that pixel's centre
    depth = np.load(tmp_path / "scene" / "depth.npy")
    y, x = 12, 16
    from geometry import image_rays

    ray = image_rays(cameras, 1, 0.01, 100.0)[y, x]
    point = ray.origins + float(depth[1, y, x]) * ray.directions
    pixel = cameras[1].project(point[None, None])[0, 0]
    torch.testing.assert_close(pixel, torch.tensor([x + 0.5, y + 0.5], dtype=torch.float64))
    assert [f["time"] for f in meta["frames"]] == [0.0, 0.5, 1.0]


def test_dynamic_video_changes_only_where_the_sphere_moves():
    base = dict(num_frames=2, width=32, height=24)
    static = render_synthetic_video(SyntheticConfig(dynamic=False, **base), show_progress=False)
    dynamic = render_synthetic_video(SyntheticConfig(dynamic=True, **base), show_progress=False)
    changed = (static.frames != dynamic.frames).any(-1).mean()
    assert 0.0 < changed < 0.3


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "cli.main", "--help"], capture_output=True, text=True, check=True)
    assert "synth" in out.stdout and "demo" in out.stdout


def test_bad_input_is_one_line_error_and_nonzero_exit_and_nothing_written(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["synth", "--out", str(out), "--frames", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "at least 2 frames" in err
    assert not out.exists()
    assert main(["synth", "--out", str(out), "--width", "33", "--quiet"]) == 2
    assert "even" in capsys.readouterr().err


def test_existing_output_is_refused_without_overwrite(tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    assert main(["synth", "--out", str(out), "--frames", "2", "--width", "16", "--height", "16", "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "user data"


@pytest.mark.slow
def test_demo_runs_the_whole_flow_and_says_where_the_video_is(tmp_path):
    from pipeline.demo import run_demo

    config = SyntheticConfig(num_frames=36, width=320, height=240, supersample=1)  # SIFT needs the pixels
    message = run_demo(tmp_path / "demo", show_progress=False, minutes=0.05, video_config=config, orbit_frames=4,
                       downscale=8)
    assert str(tmp_path / "demo" / "run" / "orbit_sweep.mp4") in message
    assert "36/36 frames registered" in message
    report = json.loads((tmp_path / "demo" / "data" / "ingest_report.json").read_text())
    assert report["config"]["masks"] == str(tmp_path / "demo" / "video" / "masks") and not report["warnings"]
    assert (tmp_path / "demo" / "run" / "orbit_sweep.mp4").stat().st_size > 0
    metrics = json.loads((tmp_path / "demo" / "run" / "eval" / "test" / "metrics.json").read_text())
    assert metrics["num_images"] == 4 and {"psnr", "ssim", "per_image", "resolution"} <= metrics.keys()
    assert (tmp_path / "demo" / "run" / "orbit_sweep_depth.mp4").exists()
