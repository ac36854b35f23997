"""Loaders round-trip and match hand-checked rays; training resumes exactly and refuses broken state."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from conftest import train_interrupted_at

import models.presets as presets
import models.registry as registry
from cli.main import main
from geometry import InputError, RunError, image_rays
from models.fast import FastFieldConfig
from pipeline.data.datasets import load_dataset
from pipeline.loaded_run import load_run
from pipeline.train import TrainConfig, train

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
LEGO = SHARED / "nerf_synthetic" / "lego"


def test_nerfstudio_loader_round_trips_what_the_synthetic_writer_wrote(synthetic_scene):
    video_frames = np.stack([iio.imread(p) for p in sorted((synthetic_scene / "images").glob("*.png"))])
    data = load_dataset(synthetic_scene)
    meta = json.loads((synthetic_scene / "transforms.json").read_text())
    assert data.format == "nerfstudio" and len(data.split("train")) + len(data.split("test")) == 8
    train_split = data.split("train")
    names = [f"frame_{i:05d}" for i in range(8) if i % 8 != 7]
    assert train_split.names == names
    np.testing.assert_array_equal(train_split.images.numpy(), video_frames[[int(n[-5:]) for n in names]])
    assert float(train_split.cameras.K[0, 0, 0]) == pytest.approx(meta["fl_x"])


def test_downscale_halves_cameras_and_images(synthetic_scene):
    full, half = load_dataset(synthetic_scene), load_dataset(synthetic_scene, downscale=2)
    assert half.split("train").images.shape[1:3] == (12, 16)
    torch.testing.assert_close(half.split("train").cameras.K[0, 0, 0], full.split("train").cameras.K[0, 0, 0] / 2)


@pytest.mark.skipif(not LEGO.exists(), reason="../shared/data/nerf_synthetic/lego is absent")
def test_blender_loader_reproduces_a_hand_checked_ray_of_lego_frame_0():
    data = load_dataset(LEGO)
    cameras = data.split("train").cameras
    # focal = 0.5 * 400 / tan(0.5 * 0.6911112070083618) = 555.5555...
    assert float(cameras.K[0, 0, 0]) == pytest.approx(555.5555, rel=1e-5)
    # Pixel (200, 200)'s centre is (200.5, 200.5): half a pixel right and down of the principal point (200, 200).
    # In OpenCV camera axes its direction is (0.5 / f, 0.5 / f, 1); in OpenGL axes (0.5 / f, -0.5 / f, -1); in
    # world space R_gl @ that, with R_gl the rotation of frame 0's transform_matrix.
    f = 0.5 * 400 / math.tan(0.5 * 0.6911112070083618)
    R_gl = torch.tensor([[-0.9999021887779236, 0.004192245192825794, -0.013345719315111637],
                         [-0.013988681137561798, -0.2996590733528137, 0.95394366979599],
                         [-4.656612873077393e-10, 0.9540371894836426, 0.29968830943107605]], dtype=torch.float64)
    expected = R_gl @ torch.tensor([0.5 / f, -0.5 / f, -1.0], dtype=torch.float64)
    ray = image_rays(cameras, 0, data.near, data.far)[200, 200]
    torch.testing.assert_close(ray.directions.double(), expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(ray.origins, torch.tensor([-0.05379832163453102, 3.845470428466797, 1.2080823183059692]))
    assert data.split("train").images.dtype == torch.uint8 and data.split("train").images.shape[-1] == 4


def test_missing_frame_image_is_named_in_the_error(synthetic_scene, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    meta = json.loads((synthetic_scene / "transforms.json").read_text())
    (broken / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"frame 0 .*does not exist"):
        load_dataset(broken)
    with pytest.raises(InputError, match="is not a dataset"):
        load_dataset(tmp_path)


def _config(scene: Path, **kw) -> TrainConfig:
    base = dict(data=str(scene), model="nerf", preset="tiny", steps=12, batch_rays=64, log_every=1, checkpoint_every=4,
                model_overrides={"num_coarse": 8, "num_fine": 8})
    return TrainConfig(**{**base, **kw})


def test_ctrl_c_saves_and_resume_continues_the_step_count_and_loss_curve_exactly(synthetic_scene, tmp_path,
                                                                                 monkeypatch):
    train(_config(synthetic_scene), tmp_path / "straight", show_progress=False)
    train_interrupted_at(_config(synthetic_scene), tmp_path / "split", 7, monkeypatch)
    train(_config(synthetic_scene), tmp_path / "split", resume=True, show_progress=False)
    read = lambda p: [json.loads(line) for line in (p / "train_log.jsonl").read_text().splitlines()]  # noqa: E731
    straight, split = read(tmp_path / "straight"), read(tmp_path / "split")
    assert [r["step"] for r in split] == list(range(1, 13))
    assert [r["loss"] for r in split] == pytest.approx([r["loss"] for r in straight], rel=1e-5)


def test_a_run_loads_and_resumes_with_the_settings_it_was_trained_with_not_todays_preset(synthetic_scene, tmp_path,
                                                                                         monkeypatch):
    run = tmp_path / "run"
    train(_config(synthetic_scene, model="fast", preset="small", steps=4, model_overrides={}), run,
          show_progress=False)
    small = presets.PRESETS["fast"]["small"]
    # the preset changes after training: other plane channels and occupancy grid (their tensors' shapes change)
    monkeypatch.setitem(presets.PRESETS["fast"], "small",
                        presets._with(small, {"channels": 4, "color_padding": 0.1}, grid_resolution=16))
    loaded = load_run(run)  # with today's preset: a size mismatch in load_state_dict
    assert loaded.model.field.config.channels == small["field"]["channels"]
    assert loaded.model.field.config.color_padding == 0.0
    assert loaded.model.grid.resolution == small["grid_resolution"]
    train(_config(synthetic_scene, model="fast", preset="small", steps=6), run, resume=True, show_progress=False)
    assert [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()] == list(
        range(1, 7))


def test_a_saved_run_lacking_a_field_setting_gets_the_fields_default_and_an_unknown_one_is_refused():
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    saved = registry.ModelConfig("fast", "small").resolved()
    assert saved["field"]["hidden"] != FastFieldConfig.hidden  # the preset's value differs from the default
    del saved["field"]["hidden"]  # a run trained before the setting existed
    model = registry.build_model(registry.ModelConfig("fast", "small", saved=saved), box)
    assert model.field.config.hidden == FastFieldConfig.hidden
    saved["field"]["no_such_setting"] = 1
    with pytest.raises(InputError, match="no_such_setting.*train it again"):
        registry.ModelConfig("fast", "small", saved=saved).resolved()


def test_a_saved_decomposition_from_before_the_dynamic_grid_loads_without_one():
    """``dynamic_occupancy`` adds a grid to the model: a run saved before the setting existed gets no grid (the
    state dict it saved has none), whatever the preset says today; one that recorded it keeps its value."""
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    saved = registry.ModelConfig("decomp").resolved()
    assert saved["dynamic_occupancy"] is True
    state = registry.build_model(registry.ModelConfig("decomp", saved=saved), box).state_dict()
    assert any(key.startswith("field.dynamic_grid.") for key in state)
    del saved["dynamic_occupancy"]
    old = registry.build_model(registry.ModelConfig("decomp", saved=saved), box)
    assert old.field.dynamic_grid is None
    old.load_state_dict({k: v for k, v in state.items() if not k.startswith("field.dynamic_grid.")})


def test_corrupted_checkpoint_is_refused_with_a_clear_error(synthetic_scene, tmp_path, capsys):
    run = tmp_path / "run"
    train(_config(synthetic_scene, steps=2), run, show_progress=False)
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    assert main(["train", "--data", str(synthetic_scene), "--out", str(run), "--resume", "--steps", "4",
                 "--quiet"]) == 2
    assert "corrupt" in capsys.readouterr().err


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(synthetic_scene, tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(_config(synthetic_scene, steps=4), run, show_progress=False)
    good = (run / "checkpoint.pt").read_bytes()
    import pipeline.train_loop as trainer

    original = trainer.sample_batch

    def poisoned(*args, **kwargs):
        rays, colors = original(*args, **kwargs)
        return rays, colors * math.nan

    monkeypatch.setattr(trainer, "sample_batch", poisoned)
    with pytest.raises(RunError, match="loss became nan at step 5"):
        train(_config(synthetic_scene, steps=8), run, resume=True, show_progress=False)
    assert (run / "checkpoint.pt").read_bytes() == good


def test_existing_run_is_not_overwritten_without_a_flag(synthetic_scene, tmp_path, capsys):
    run = tmp_path / "run"
    train(_config(synthetic_scene, steps=1), run, show_progress=False)
    assert main(["train", "--data", str(synthetic_scene), "--model", "nerf", "--out", str(run), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(fl_x=0.0), "'fl_x' must be positive"),
    (lambda m: m["frames"][0]["transform_matrix"][0].__setitem__(0, 3.0), "not a rigid transform"),
    (lambda m: m.update(near=5.0, far=1.0), "near"),
    (lambda m: m["frames"][1].update(time=1.5), r"times must lie in \[0, 1\]"),
])
def test_bad_cameras_in_a_dataset_give_a_one_line_error_from_the_cli(synthetic_scene, tmp_path, capsys, edit,
                                                                      message):
    broken = tmp_path / "broken"

    shutil.copytree(synthetic_scene, broken)
    meta = json.loads((broken / "transforms.json").read_text())
    edit(meta)
    (broken / "transforms.json").write_text(json.dumps(meta))
    assert main(["train", "--data", str(broken), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(message, err), err
    assert not (tmp_path / "run").exists()


def test_learning_rate_decays_over_the_budget_or_an_explicit_schedule():
    from pipeline.train_config import learning_rate, training_progress

    by_steps = TrainConfig(data="x", steps=100, lr=1e-2, lr_final=1e-3)
    assert training_progress(by_steps, 50, 1e6) == 0.5  # no time budget: steps decide
    timed = TrainConfig(data="x", steps=10**6, max_minutes=10, lr=1e-2, lr_final=1e-3)
    assert training_progress(timed, 10, 300.0) == pytest.approx(0.5)
    assert learning_rate(timed, 0.5) == pytest.approx(1e-2 * 0.1**0.5) and learning_rate(timed, 1.0) == pytest.approx(1e-3)
    # a run that stops at 10 minutes of a 60-minute schedule has only decayed a sixth of the way
    early = TrainConfig(data="x", steps=10**6, max_minutes=10, schedule_minutes=60, lr=1e-2, lr_final=1e-3)
    assert training_progress(early, 10, 600.0) == pytest.approx(1 / 6)
    with pytest.raises(InputError, match="schedule-minutes"):
        TrainConfig(data="x", schedule_minutes=0, lr=1e-2, lr_final=1e-3, batch_rays=8).validate()


def test_the_fused_adam_makes_the_same_updates_as_the_default_one():
    from pipeline.train_loop import make_adam

    torch.manual_seed(0)
    ours = [torch.nn.Parameter(torch.randn(50, 7)) for _ in range(3)]
    reference = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    fused, plain = make_adam(ours, 1e-2), torch.optim.Adam(reference, lr=1e-2)
    for _ in range(20):
        for p, q in zip(ours, reference):
            p.grad = torch.randn_like(p)
            q.grad = p.grad.clone()
        fused.step()
        plain.step()
    assert max(float((p - q).detach().abs().max()) for p, q in zip(ours, reference)) < 1e-6


def test_jittered_times_stay_in_the_clip_move_at_most_the_amount_and_cover_the_ends_evenly():
    from pipeline.data.datasets import jitter_times

    generator = torch.Generator().manual_seed(0)
    times = torch.rand(200_000, 1, generator=generator)
    moved = jitter_times(times, 0.1, generator)
    assert moved.shape == times.shape and float(moved.min()) >= 0 and float(moved.max()) <= 1
    # reflected at the ends: a time within the amount of an end moves at most the amount, folded back
    fold = torch.minimum((moved - times).abs(), (moved + times).abs()).minimum((2 - moved - times).abs())
    assert float(fold.max()) <= 0.1 + 1e-6
    # uniform times stay uniform (reflection piles nothing at 0 or 1): each tenth of the clip holds a tenth
    counts = torch.histc(moved, bins=10, min=0, max=1) / len(times)
    assert counts.sub(0.1).abs().max() < 0.005
    # a frame at t = 0 spreads over [0, amount] evenly, none below 0
    ends = jitter_times(torch.zeros(100_000, 1), 0.05, generator)
    assert float(ends.max()) <= 0.05 and float(ends.mean()) == pytest.approx(0.025, abs=1e-3)
    assert torch.equal(jitter_times(times, 0.0, generator), times)


def test_the_time_jitter_shrinks_to_nothing_at_its_end_and_bad_values_are_refused():
    from pipeline.train_config import time_jitter

    constant = TrainConfig(data="x", time_jitter=0.02)
    assert time_jitter(constant, 0.0) == time_jitter(constant, 1.0) == 0.02
    decaying = TrainConfig(data="x", time_jitter=0.04, time_jitter_until=0.5)
    assert time_jitter(decaying, 0.0) == 0.04 and time_jitter(decaying, 0.25) == pytest.approx(0.02)
    assert time_jitter(decaying, 0.5) == 0.0 and time_jitter(decaying, 0.9) == 0.0
    assert time_jitter(TrainConfig(data="x"), 0.3) == 0.0  # unset: off
    for bad, match in (({"time_jitter": -0.1}, "time_jitter is"), ({"time_jitter": 1.5}, "time_jitter is"),
                       ({"time_jitter": 0.1, "time_jitter_until": 0.0}, "time_jitter_until")):
        with pytest.raises(InputError, match=match):
            TrainConfig(data="x", lr=1e-2, lr_final=1e-3, batch_rays=8, **bad).validate()


def test_a_jittered_batch_differs_only_in_its_times(synthetic_video):
    from pipeline.distributed import TrainSync
    from pipeline.train_loop import init_state, training_batch

    dataset = load_dataset(synthetic_video)
    batches = {}
    for amount in (0.0, 0.2):
        config = TrainConfig(data=str(synthetic_video), model="fastdyn", steps=2,
                             model_overrides={"time_jitter": amount}).with_preset_defaults()
        state = init_state(config, dataset, torch.device("cpu"))
        batches[amount] = training_batch(state, config, dataset, TrainSync())
    (plain, target, _, _), (jittered, jittered_target, _, _) = batches[0.0], batches[0.2]
    assert torch.equal(plain.origins, jittered.origins) and torch.equal(target, jittered_target)
    shift = (jittered.times - plain.times).abs()
    assert float(shift.max()) <= 0.2 + 1e-6 and float(shift.mean()) > 0.02
