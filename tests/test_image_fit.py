"""Image fitting: the encoding helps, PSNR is right, the held-out split is honest, bad input is refused."""

from __future__ import annotations

import json
import math

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from cli.main import main
from models.encodings import GaussianFourierEncoding, PositionalEncoding
from models.hardware import choose_precision
from pipeline.image_fit import ImageFitConfig, fit_image, pixel_coordinates, split_masks
from pipeline.metrics import psnr


def _stripes(tmp_path, size=32) -> str:
    """A 32x32 image with detail at several frequencies (a coordinate MLP without encoding blurs it)."""
    y, x = np.mgrid[0:size, 0:size] / size
    image = np.stack([0.5 + 0.5 * np.sin(2 * np.pi * 6 * x), 0.5 + 0.5 * np.cos(2 * np.pi * 5 * y),
                      ((x * 8).astype(int) + (y * 8).astype(int)) % 2], axis=-1)
    path = tmp_path / "stripes.png"
    iio.imwrite(path, (image * 255).astype(np.uint8))
    return str(path)


def test_positional_encoding_beats_no_encoding_on_a_32px_image(tmp_path):
    image = _stripes(tmp_path)
    common = dict(image=image, size=32, steps=300, width=128, layers=3, protocol="all", precision="fp32")
    pe = fit_image(ImageFitConfig(encoding="pe", frequencies=5, **common), show_progress=False)
    raw = fit_image(ImageFitConfig(encoding="none", **common), show_progress=False)
    assert pe.metrics["psnr_train"] > raw.metrics["psnr_train"] + 8.0


def test_psnr_matches_a_hand_computed_value():
    target = torch.zeros(2, 2, 3)
    prediction = torch.zeros(2, 2, 3)
    prediction[0, 0] = 0.1  # 3 of 12 values off by 0.1: MSE = 3 * 0.01 / 12 = 0.0025, PSNR = -10 log10(0.0025)
    assert psnr(prediction, target) == pytest.approx(26.0206, abs=1e-4)
    assert psnr(target, target) == math.inf


def test_holdout_split_is_disjoint_quarter_of_even_rows_and_columns():
    train, test = split_masks(5, 6, "holdout")
    assert not (train & test).any() and (train | test).all()
    assert train.sum() == 3 * 3 and train[0, 0] and train[2, 4] and not train[1, 0] and not train[0, 1]


def test_training_never_sees_a_test_pixel(tmp_path):
    # Two images that differ only on held-out pixels must give bit-identical fits.
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    other = base.copy()
    _, test = split_masks(16, 16, "holdout")
    other[test.numpy()] = 255 - other[test.numpy()]
    iio.imwrite(tmp_path / "a.png", base)
    iio.imwrite(tmp_path / "b.png", other)
    fits = [fit_image(ImageFitConfig(image=str(tmp_path / n), size=16, steps=20, width=32, layers=2,
                                     frequencies=3, precision="fp32"), show_progress=False) for n in ("a.png", "b.png")]
    torch.testing.assert_close(fits[0].reconstruction, fits[1].reconstruction, rtol=0, atol=0)
    assert fits[0].metrics["psnr_train"] == fits[1].metrics["psnr_train"]
    assert fits[0].metrics["psnr_test"] != fits[1].metrics["psnr_test"]


def test_coordinates_of_pixel_centres_span_the_longer_side_symmetrically():
    coords = pixel_coordinates(2, 4)  # longer side 4: x centres 0.5..3.5 -> (-0.75, -0.25, 0.25, 0.75)
    assert coords[0, :, 0].tolist() == [-0.75, -0.25, 0.25, 0.75]
    assert coords[:, 0, 1].tolist() == [-0.25, 0.25]  # same scale along y


def test_encoders_share_one_interface():
    pe = PositionalEncoding(2, 4)
    gauss = GaussianFourierEncoding(2, 16, seed=1)
    x = torch.rand(5, 2)
    assert pe(x).shape == (5, pe.out_dim) == (5, 16) and gauss(x).shape == (5, gauss.out_dim) == (5, 32)
    torch.testing.assert_close(GaussianFourierEncoding(2, 16, seed=1)(x), gauss(x))  # fixed by the seed


def test_fit_image_cli_writes_its_outputs(tmp_path):
    out = tmp_path / "run"
    assert main(["fit-image", _stripes(tmp_path), "--out", str(out), "--size", "16", "--steps", "5", "--width", "16",
                 "--layers", "1", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"psnr_train", "psnr_test", "steps", "seconds", "params"} <= metrics.keys() and metrics["steps"] == 5
    config = json.loads((out / "config.json").read_text())
    assert config["steps"] == 5
    # the default precision is resolved for this CPU and recorded with the reason and the CPU
    assert config["precision"] == choose_precision("auto")[0] == metrics["precision"]
    assert config["precision_reason"].startswith("auto:") and config["cpu"]["model"]
    assert (out / "reconstruction.png").exists() and (out / "psnr_curve.png").exists()


@pytest.mark.parametrize("setup, flags, message", [
    ("missing", [], "does not exist"),
    ("text", [], "not a readable image"),
    ("tiny", [], "at least 2x2"),
    ("good", ["-L", "-1"], "L must be >= 0"),
    ("good", ["--lr", "0"], "--lr must be a positive"),
])
def test_bad_input_gives_one_line_error_and_exit_2(tmp_path, capsys, setup, flags, message):
    path = tmp_path / "input.png"
    if setup == "text":
        path.write_text("not an image at all")
    elif setup == "tiny":
        iio.imwrite(path, np.zeros((1, 1, 3), dtype=np.uint8))
    elif setup == "good":
        path = _stripes(tmp_path)
    out = tmp_path / "out"
    assert main(["fit-image", str(path), "--out", str(out), "--steps", "2", "--quiet", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not out.exists()
