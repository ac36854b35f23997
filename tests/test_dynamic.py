"""Dynamic models on a tiny synthetic moving scene (``tests/moving_ball.py``): a ball that slides along x while one
camera circles it (monocular: every frame is a new view at a new time). Held-out frames are novel views at novel
times. The MLP models' learning test is in ``test_dynamic_mlp.py``."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from moving_ball import FOCAL, SIZE, cameras, render_ball, train_and_score, write_scene

from geometry import InputError, image_rays, opencv_to_opengl_c2w
from models.dynamic import DeformationConfig, DeformationField
from models.registry import ModelConfig, build_model
from pipeline.evaluate import evaluate
from pipeline.train import TrainConfig, train


@pytest.fixture(scope="module")
def moving_ball(tmp_path_factory) -> str:
    return write_scene(tmp_path_factory.mktemp("ball"))


FAST_TRAINING = dict(lr=2e-2, lr_final=2e-3, batch_rays=2048,
                     model_overrides={"resolutions": (16, 32, 64), "hidden": 64, "grid_resolution": 24})


# The fast models' own motion: fastdyn's space-time planes, fastdef's grid deformation (both at a few time cells).
FAST_MOTION = {"fastdyn": {"time_resolution": 12, "time_bins": 4},
               "fastdef": {"deformation": {"resolutions": (8, 16), "channels": 8, "time_resolution": 12, "hidden": 32}}}


@pytest.fixture(scope="module")
def static_fast_psnr(moving_ball, tmp_path_factory) -> float:
    return train_and_score(moving_ball, tmp_path_factory.mktemp("fast"), "fast", "small", 200, **FAST_TRAINING)[1]


@pytest.mark.parametrize("model", ["fastdyn", "fastdef"])
@pytest.mark.slow
def test_the_fast_models_learn_the_motion_and_beat_the_static_model_on_held_out_times(model, moving_ball,
                                                                                      static_fast_psnr, tmp_path):
    before, dynamic = train_and_score(moving_ball, tmp_path, model, "small", 200,
                                       **{**FAST_TRAINING, "model_overrides": {**FAST_TRAINING["model_overrides"],
                                                                               **FAST_MOTION[model]}})
    assert dynamic > before + 8, (before, dynamic)
    assert dynamic > static_fast_psnr + 2, (static_fast_psnr, dynamic)  # measured: fastdyn 23.3 against 20.2 dB


def test_npz_near_and_far_are_read_when_given(moving_ball, tmp_path):
    from pipeline.data.datasets import load_dataset

    assert (load_dataset(moving_ball).near, load_dataset(moving_ball).far) == (2.0, 6.0)  # Blender's
    tight = load_dataset(write_scene(tmp_path, near=1.2, far=3.8))  # cameras 2.5 from the centre
    assert (tight.near, tight.far) == pytest.approx((1.2, 3.8))


def test_deformation_is_exactly_zero_at_time_zero():
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    deformation = DeformationField(DeformationConfig(width=32, depth=3, skip=0), aabb)
    torch.nn.init.normal_(deformation.mlp.output.weight)  # not the zero initialisation: a trained-looking net
    torch.nn.init.normal_(deformation.mlp.output.bias)
    points = torch.rand(100, 3) * 2 - 1
    at_zero = deformation(points, torch.zeros(100, 1))
    later = deformation(points, torch.full((100, 1), 0.5))
    assert (at_zero == 0).all() and later.abs().min() > 0


@pytest.mark.parametrize("model", ["tnerf", "dnerf", "fastdyn", "fastdef"])
def test_dynamic_models_refuse_missing_times_and_times_outside_the_clip(model):
    renderer = build_model(ModelConfig(model, "small" if model.startswith("fast") else "tiny"),
                           torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    rays = image_rays(cameras().to(dtype=torch.float32), 0, 0.5, 4.0).reshape(-1)
    with pytest.raises(InputError, match="needs a time"):
        renderer(rays, randomized=False)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        renderer(rays.with_times(1.5), randomized=False)
    out = renderer(rays.with_times(0.5), randomized=False)
    assert out.rgb.shape == (SIZE * SIZE, 3) and torch.isfinite(out.rgb).all()


def test_a_dataset_without_times_is_refused_by_dynamic_models(tmp_path):
    views = cameras()
    images = np.stack([render_ball(image_rays(views, i, 0.1, 10.0), 0.0).numpy() for i in range(8)])
    np.savez(tmp_path / "static.npz", images=images, poses=opencv_to_opengl_c2w(views.c2w[:8].double()).numpy(),
             focal=FOCAL)
    with pytest.raises(InputError, match="no frame times"):
        train(TrainConfig(data=str(tmp_path / "static.npz"), model="tnerf", preset="tiny", steps=1), tmp_path / "run",
              show_progress=False)


def test_time_sweeps_render_from_a_trained_dynamic_run_and_are_refused_for_static_ones(moving_ball, tmp_path):
    import json

    from pipeline.render import OrbitConfig, render_orbit

    for model in ("fastdyn", "fast"):
        train(TrainConfig(data=moving_ball, model=model, preset="small", steps=2, checkpoint_every=10**6),
              tmp_path / model, show_progress=False)
    metrics = evaluate(tmp_path / "fastdyn", "test", show_progress=False)
    assert metrics["psnr_vs_time"] == "psnr_vs_time.png" and [e["time"] for e in metrics["per_image"]] == sorted(
        e["time"] for e in metrics["per_image"])  # held-out frames carry their times
    assert (tmp_path / "fastdyn" / "eval" / "test" / "psnr_vs_time.png").stat().st_size > 0
    sweep = render_orbit(tmp_path / "fastdyn", OrbitConfig(frames=3, fps=3, time_sweep=True), show_progress=False)
    assert sweep["times"] == [0.0, 0.5, 1.0] and (tmp_path / "fastdyn" / "orbit_sweep.mp4").stat().st_size > 0
    fixed = render_orbit(tmp_path / "fastdyn", OrbitConfig(frames=3, fps=3, fixed_camera=5), show_progress=False)
    assert fixed["orbit"].endswith("camera5_sweep.mp4")
    frozen = render_orbit(tmp_path / "fastdyn", OrbitConfig(frames=2, fps=2, time=0.25), show_progress=False)
    assert frozen["times"] == [0.25, 0.25]
    assert json.loads((tmp_path / "fastdyn" / "orbit.json").read_text())["time"] == 0.25
    with pytest.raises(InputError, match="need a dynamic model"):
        render_orbit(tmp_path / "fast", OrbitConfig(frames=2, time_sweep=True), show_progress=False)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        render_orbit(tmp_path / "fastdyn", OrbitConfig(frames=2, time=1.5), show_progress=False)
    with pytest.raises(InputError, match="training camera"):
        render_orbit(tmp_path / "fastdyn", OrbitConfig(frames=2, fixed_camera=999), show_progress=False)


def test_holding_out_times_moves_every_kth_training_time_out_of_training(moving_ball, tmp_path):
    from pipeline.data.datasets import HELD_OUT_TIMES, load_dataset

    full = load_dataset(moving_ball)
    held = load_dataset(moving_ball, holdout_times=4)
    train_times, held_times = held.split("train").times, held.split(HELD_OUT_TIMES).times
    assert len(train_times) + len(held_times) == len(full.split("train"))
    assert len(held_times) == len(full.split("train")) // 4
    assert not set(train_times.tolist()) & set(held_times.tolist())  # the held-out times are never trained on
    # each held-out time lies strictly between trained ones: interpolation, not extrapolation
    assert train_times.min() < held_times.min() and held_times.max() < train_times.max()
    assert torch.equal(held.split("test").times, full.split("test").times)  # the test split is untouched
    with pytest.raises(InputError, match="at least 2"):
        load_dataset(moving_ball, holdout_times=1)
    train(TrainConfig(data=moving_ball, model="fastdyn", preset="small", steps=2, holdout_times=4,
                      checkpoint_every=10**6), tmp_path / "run", show_progress=False)
    metrics = evaluate(tmp_path / "run", HELD_OUT_TIMES, show_progress=False)
    assert metrics["num_images"] == len(held_times)
    # both protocols in metrics.json: the mean of per-image PSNRs and the PSNR of the pooled MSE (D-NeRF's)
    from pipeline.metrics import mse_to_psnr, pooled_psnr

    views = metrics["per_image"]
    assert metrics["psnr"] == pytest.approx(float(np.mean([mse_to_psnr(v["mse"]) for v in views])))
    assert metrics["psnr_pooled"] == pytest.approx(pooled_psnr([v["mse"] for v in views]))
    assert metrics["psnr_pooled"] <= metrics["psnr"] + 1e-9  # Jensen: pooling never scores higher
    assert {"ssim_valid", "protocol"} <= set(metrics) and all("ssim_valid" in v for v in views)


def test_holding_out_the_ends_leaves_training_times_strictly_inside_the_clip(moving_ball):
    from pipeline.data.datasets import HELD_OUT_TIMES, load_dataset

    full = load_dataset(moving_ball).split("train").times
    ends = load_dataset(moving_ball, holdout_ends=True)
    train_times, held = ends.split("train").times, ends.split(HELD_OUT_TIMES).times
    assert sorted(held.tolist()) == [full.min().item(), full.max().item()]  # only the first and the last
    assert full.min() < train_times.min() and train_times.max() < full.max()
    both = load_dataset(moving_ball, holdout_times=4, holdout_ends=True)
    inner = load_dataset(moving_ball, holdout_times=4).split(HELD_OUT_TIMES).times
    assert sorted(both.split(HELD_OUT_TIMES).times.tolist()) == sorted(inner.tolist() + held.tolist())
    assert len(both.split("train")) + len(both.split(HELD_OUT_TIMES)) == len(full)


def test_a_time_beyond_the_training_frames_is_rendered_at_the_nearest_trained_time(moving_ball, tmp_path):
    from dataclasses import replace

    from pipeline.data.datasets import HELD_OUT_TIMES
    from pipeline.loaded_run import held_time, load_run, render_view, trained_time_range

    assert held_time(None, (0.1, 0.9)) is None and held_time(1.0, None) == 1.0
    assert (held_time(0.0, (0.1, 0.9)), held_time(0.5, (0.1, 0.9)), held_time(1.0, (0.1, 0.9))) == (0.1, 0.5, 0.9)
    train(TrainConfig(data=moving_ball, model="fastdyn", preset="small", steps=30, holdout_ends=True,
                      checkpoint_every=10**6, **FAST_TRAINING), tmp_path / "run", show_progress=False)
    asked = load_run(tmp_path / "run")
    assert asked.time_range is None  # by default a view is rendered at its own time
    trained = asked.dataset.split("train").times
    span = trained_time_range(asked.dataset)
    assert span == (trained.min().item(), trained.max().item())
    held = replace(asked, time_range=span)
    views = asked.dataset.split(HELD_OUT_TIMES)
    last = int(views.times.argmax())
    beyond = render_view(held, views.cameras, last, 1.0).rgb
    assert torch.equal(beyond, render_view(held, views.cameras, last, span[1]).rgb)
    # the field's own guess at t = 1 differs from the last trained time's
    assert not torch.equal(beyond, render_view(asked, views.cameras, last, 1.0).rgb)
    metrics = evaluate(tmp_path / "run", HELD_OUT_TIMES, show_progress=False, hold_times=True)
    assert metrics["times_held_to"] == list(span)
    assert sorted(e.get("rendered_time") for e in metrics["per_image"]) == sorted(span)
    free = evaluate(tmp_path / "run", HELD_OUT_TIMES, show_progress=False)
    assert free["times_held_to"] is None and not any("rendered_time" in e for e in free["per_image"])


def test_random_training_backgrounds_only_for_rgba_data(moving_ball):
    """Random colours for RGBA data under the occupancy presets; for RGB data only with opaque_random_background
    (the pixel is the scene's, so a field that lets the background through is wrong by the colour)."""
    from pipeline.data.datasets import load_dataset
    from pipeline.train_loop import training_background

    rgb = load_dataset(moving_ball)  # the npz is RGB: its background is baked into the pixels
    generator = torch.Generator().manual_seed(0)
    assert torch.equal(training_background(TrainConfig(data=moving_ball, model="fastdyn").with_preset_defaults(), rgb,
                                           16, generator), rgb.background)
    opaque = TrainConfig(data=moving_ball, model="fastdyn",
                         model_overrides={"opaque_random_background": True}).with_preset_defaults()
    colours = training_background(opaque, rgb, 16, generator)
    assert colours.shape == (16, 3) and colours.std() > 0.1
    assert torch.equal(training_background(replace(opaque, random_background=False), rgb, 16, generator),
                       rgb.background)  # only with random_background, as for RGBA data
    rgba = load_dataset(moving_ball)
    split = rgba.splits["train"]
    split.images = torch.cat([split.images, torch.full_like(split.images[..., :1], 255)], dim=-1)
    fastdyn = TrainConfig(data=moving_ball, model="fastdyn").with_preset_defaults()
    colours = training_background(fastdyn, rgba, 16, generator)
    assert colours.shape == (16, 3) and colours.std() > 0.1
    fixed = training_background(TrainConfig(data=moving_ball, random_background=False), rgba, 16, generator)
    assert torch.equal(fixed, rgba.background)
    for model in ("nerf", "tnerf", "dnerf"):  # the MLPs train on the fixed background, as their papers did
        mlp = TrainConfig(data=moving_ball, model=model, preset="tiny").with_preset_defaults()
        assert torch.equal(training_background(mlp, rgba, 16, generator), rgba.background)


def test_dnerf_renders_its_canonical_scene_and_the_deformation_size(tmp_path):
    """The canonical render equals the render at t = 0 (dx = 0 there); the composited |dx| matches the
    offset the deformation network gives at the surface."""
    from models.dynamic import canonical_renderer
    from models.rendering import render_chunked

    torch.manual_seed(0)
    renderer = build_model(ModelConfig("dnerf", "tiny"), torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    for field in (renderer.coarse, renderer.fine):  # a deformation that moves every point by exactly 0.1 along z
        torch.nn.init.zeros_(field.deformation.mlp.output.weight)
        field.deformation.mlp.output.bias.data = torch.tensor([0.0, 0.0, 0.1])
    rays = image_rays(cameras().to(dtype=torch.float32), 0, 0.5, 4.0).reshape(-1)
    background = torch.ones(3)
    canonical = render_chunked(canonical_renderer(renderer), rays, 1024, background)
    at_zero = render_chunked(renderer, rays.with_times(0.0), 1024, background)
    later = render_chunked(renderer, rays.with_times(0.5), 1024, background)
    assert torch.allclose(canonical.rgb, at_zero.rgb, atol=1e-6)
    assert torch.equal(at_zero.deformation_magnitude, torch.zeros_like(at_zero.opacity))
    # 0.1 in box units (half-extent 1) times each ray's opacity: sum_i w_i |dx_i| = 0.1 * sum_i w_i
    assert torch.allclose(later.deformation_magnitude, 0.1 * later.opacity, atol=1e-5)
    with pytest.raises(InputError, match="deformation models"):
        canonical_renderer(build_model(ModelConfig("tnerf", "tiny"), torch.tensor([[-1.0] * 3, [1.0] * 3])))


def test_fastdef_renders_its_canonical_scene_and_the_deformation_size():
    """With dx = 0 (its initialisation) fastdef renders its canonical scene at every time, and the canonical
    renderer's own grid, probed from the canonical density, matches the model's; a constant offset of 0.1 along z
    composites to 0.1 times each ray's opacity."""
    from models.dynamic import canonical_renderer
    from models.rendering import render_chunked

    torch.manual_seed(0)
    renderer = build_model(ModelConfig("fastdef", "small"), torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    torch.manual_seed(1)
    renderer.before_step(0)  # the first grid refresh
    torch.manual_seed(1)  # the same probe points
    canonical = canonical_renderer(renderer)
    assert torch.equal(canonical.grid.occupied, renderer.grid.occupied) and 0 < canonical.grid.occupied_fraction() < 1
    rays = image_rays(cameras().to(dtype=torch.float32), 0, 0.5, 4.0).reshape(-1)
    background = torch.ones(3)
    still = render_chunked(canonical, rays, 1024, background)
    assert still.opacity.max() > 0.1  # something to see
    for time in (0.0, 0.7):
        assert torch.allclose(render_chunked(renderer, rays.with_times(time), 1024, background).rgb, still.rgb,
                              atol=1e-6)
    renderer.field.deformation.mlp.output.bias.data = torch.tensor([0.0, 0.0, 0.1])
    shifted = render_chunked(renderer, rays.with_times(0.7), 1024, background)
    # 0.1 in box units (half-extent 1) times each ray's opacity: sum_i w_i |dx_i| = 0.1 * sum_i w_i
    assert torch.allclose(shifted.deformation_magnitude, 0.1 * shifted.opacity, atol=1e-5)
    with pytest.raises(InputError, match="deformation models"):
        canonical_renderer(build_model(ModelConfig("fastdyn", "small"), torch.tensor([[-1.0] * 3, [1.0] * 3])))


def test_a_fastdef_run_renders_its_canonical_scene_and_deformation_videos(moving_ball, tmp_path):
    from pathlib import Path

    from pipeline.render import OrbitConfig, render_orbit

    run = tmp_path / "fastdef"
    train(TrainConfig(data=moving_ball, model="fastdef", preset="small", steps=2, checkpoint_every=10**6), run,
          show_progress=False)
    canonical = render_orbit(run, OrbitConfig(frames=2, fps=2, canonical=True), show_progress=False)
    assert Path(canonical["orbit"]).name == "orbit_canonical.mp4" and Path(canonical["orbit"]).stat().st_size > 0
    assert "deformation" not in canonical  # the canonical scene is not deformed
    config = OrbitConfig(frames=2, fps=2, time=0.5)
    moving = render_orbit(run, config, show_progress=False)
    assert Path(moving["deformation"]).stat().st_size > 0
    # the colour scale's top is the largest |dx| a pixel of the video saw (1.0 when nothing moved at all)
    from pipeline.loaded_run import load_run, render_view
    from pipeline.render import orbit_cameras

    loaded = load_run(run)
    cameras = orbit_cameras(loaded, config)
    top = max(float(render_view(loaded, cameras, i, 0.5).deformation_magnitude.max()) for i in range(2))
    assert moving["deformation_max"] == pytest.approx(top or 1.0, rel=1e-5)
    with pytest.raises(InputError, match="deformation model"):
        train(TrainConfig(data=moving_ball, model="fastdyn", preset="small", steps=1, checkpoint_every=10**6),
              tmp_path / "fastdyn", show_progress=False)
        render_orbit(tmp_path / "fastdyn", OrbitConfig(frames=2, canonical=True), show_progress=False)
