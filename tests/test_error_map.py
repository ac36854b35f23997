"""The error map (pipeline.data.error_map): draws by tile error, a pixel uniform inside its tile and inside its
image, the running update, its checkpoint round trip, and the training that leans on it."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import train_interrupted_at

from geometry import Cameras, InputError
from geometry.rays import sample_pixels
from pipeline.data.error_map import ErrorMap
from pipeline.train import TrainConfig, train


def _cameras(widths=(20, 20, 13), heights=(16, 16, 9)) -> Cameras:
    n = len(widths)
    return Cameras.from_params(10.0, 10.0, 5.0, 4.0, torch.tensor(widths), torch.tensor(heights),
                               torch.eye(4).expand(n, 4, 4))


def _map(tiles_along: int = 5) -> ErrorMap:
    return ErrorMap.for_cameras(_cameras(), tiles_along)  # 20 px / 5 -> tiles of 4 px, a 4 x 5 grid an image


def test_tiles_cover_the_largest_image_and_nothing_is_drawn_by_error_before_an_update():
    error_map = _map()
    assert error_map.tile == 4 and tuple(error_map.error.shape) == (3, 4, 5)
    cameras = _cameras()
    drawn = error_map.draw(500, torch.Generator().manual_seed(3))
    uniform = sample_pixels(cameras, 500, torch.Generator().manual_seed(3))
    assert all(torch.equal(a, b) for a, b in zip(drawn, uniform))  # the uniform draw, to the bit


def test_draws_land_in_the_tiles_with_error_in_proportion_and_inside_their_image():
    error_map = _map()
    # image 2 is 13 x 9: its tile at columns 12-15, rows 8-11 holds one pixel (12, 8); tile (row 0, col 1) of
    # image 0 three times its error
    error_map.update(torch.tensor([2, 0]), torch.tensor([[12, 8], [5, 2]]), torch.tensor([1.0, 3.0]))
    camera, pixels = error_map.draw(40000, torch.Generator().manual_seed(0))
    in_edge = camera == 2
    assert torch.equal(pixels[in_edge], torch.tensor([[12, 8]]).expand(int(in_edge.sum()), 2))
    assert float(in_edge.float().mean()) == pytest.approx(0.25, abs=0.01)
    first = pixels[camera == 0]
    assert bool(((first[:, 0] >= 4) & (first[:, 0] < 8) & (first[:, 1] < 4)).all())
    # uniform inside the tile: each of its 16 pixels about 1/16 of the draws
    counts = torch.bincount((first[:, 1] * 4 + first[:, 0] - 4), minlength=16).float() / len(first)
    assert torch.allclose(counts, torch.full((16,), 1 / 16), atol=0.01)


def test_the_update_takes_a_batch_mean_then_moves_a_share_of_the_way():
    error_map = _map()
    cameras, pixels = torch.tensor([1, 1, 1]), torch.tensor([[0, 0], [3, 3], [19, 15]])  # two rays in tile (0, 0)
    error_map.update(cameras, pixels, torch.tensor([0.2, 0.4, 1.0]), rate=0.25)
    assert float(error_map.error[1, 0, 0]) == pytest.approx(0.3)  # first seen: the mean of its two rays
    assert float(error_map.error[1, 3, 4]) == pytest.approx(1.0)
    error_map.update(torch.tensor([1]), torch.tensor([[1, 2]]), torch.tensor([0.7]), rate=0.25)
    assert float(error_map.error[1, 0, 0]) == pytest.approx(0.3 + 0.25 * (0.7 - 0.3))
    assert int(error_map.seen.sum()) == 2 and float(error_map.error[0].abs().sum()) == 0


def test_the_map_round_trips_through_its_state_and_refuses_another_images():
    error_map = _map()
    error_map.update(torch.tensor([0]), torch.tensor([[6, 6]]), torch.tensor([0.5]))
    copy = _map()
    copy.load_state_dict(error_map.state_dict())
    assert torch.equal(copy.error, error_map.error) and torch.equal(copy.seen, error_map.seen)
    with pytest.raises(ValueError, match="does not fit"):
        ErrorMap.for_cameras(_cameras((40, 40, 40), (30, 30, 30)), 5).load_state_dict(error_map.state_dict())


def _fast(scene, **kw) -> TrainConfig:
    base = dict(data=str(scene), model="fast", preset="small", steps=8, batch_rays=128, log_every=1,
                checkpoint_every=4, error_sampling=0.5)
    return TrainConfig(**{**base, **kw})


def test_error_sampling_trains_resumes_exactly_and_records_its_share(synthetic_scene, tmp_path, monkeypatch):
    """A run split by Ctrl-C and resumed draws the same batches as one run: the checkpoint carries the map."""
    straight = train(_fast(synthetic_scene), tmp_path / "straight", show_progress=False)
    train_interrupted_at(_fast(synthetic_scene), tmp_path / "split", 6, monkeypatch)
    train(_fast(synthetic_scene), tmp_path / "split", resume=True, show_progress=False)
    read = lambda p: [json.loads(line)["loss"] for line in (p / "train_log.jsonl").read_text().splitlines()]  # noqa
    assert read(tmp_path / "split") == pytest.approx(read(tmp_path / "straight"), rel=1e-5)
    saved = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    assert bool(saved["error_map"]["seen"].any()) and straight["step"] == 8
    assert json.loads((tmp_path / "straight" / "config.json").read_text())["train"]["error_sampling"] == 0.5
    # and the draws differ from uniform ones: the same seed without the map trains on other rays
    train(_fast(synthetic_scene, error_sampling=0.0), tmp_path / "uniform", show_progress=False)
    assert read(tmp_path / "uniform")[3:] != pytest.approx(read(tmp_path / "straight")[3:], rel=1e-3)


def test_the_batch_leans_towards_the_pixels_with_error(synthetic_scene):
    """After steps whose targets are wrong in one image only, half the batch (the drawn share) comes from it."""
    from pipeline.data.datasets import load_dataset
    from pipeline.distributed import TrainSync
    from pipeline.train_loop import init_state, training_batch

    config = _fast(synthetic_scene).with_preset_defaults()
    dataset = load_dataset(synthetic_scene)
    state = init_state(config, dataset, torch.device("cpu"))
    cameras, pixels = sample_pixels(dataset.split("train").cameras, 4000, torch.Generator().manual_seed(0))
    state.error_map.update(cameras, pixels, (cameras == 2).float() + 1e-6)
    _, _, _, (drawn, _, _) = training_batch(state, config, dataset, TrainSync())
    share = float((drawn == 2).float().mean())
    uniform = 1 / len(dataset.split("train"))
    assert share == pytest.approx(0.5 + 0.5 * uniform, abs=0.08)


def test_bad_error_sampling_is_one_line(synthetic_scene, synthetic_video, tmp_path):
    for share in (-0.1, 1.0, 2.0):
        with pytest.raises(InputError, match="--error-sampling"):
            train(_fast(synthetic_scene, error_sampling=share), tmp_path / f"bad{share}", show_progress=False)
    with pytest.raises(InputError, match="ray patches"):
        train(TrainConfig(data=str(synthetic_video), model="decomp", steps=2, error_sampling=0.2,
                          model_overrides={"robust_patch": 3}), tmp_path / "patch", show_progress=False)
    assert not (tmp_path / "patch" / "checkpoint.pt").exists()


def test_the_decomposition_leans_on_its_static_layers_error():
    from models.decomposition import DecompositionRenderer
    from models.rendering import RenderOutput

    target = torch.zeros(2, 3)
    out = RenderOutput(rgb=torch.zeros(2, 3), depth=torch.zeros(2, 1), opacity=torch.ones(2, 1),
                       layers={"static_alone_rgb": torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.3, 0.3]])})
    errors = DecompositionRenderer.ray_errors(None, out, target)
    torch.testing.assert_close(errors, torch.tensor([0.0, 0.09]))
    out.layers.clear()
    torch.testing.assert_close(DecompositionRenderer.ray_errors(None, out, target), torch.zeros(2))
