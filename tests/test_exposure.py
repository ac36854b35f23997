"""The per-time exposure correction (models.exposure) and how the occupancy renderer applies it."""

from __future__ import annotations

import pytest
import torch

from geometry import image_rays
from geometry.errors import InputError
from models.exposure import TimeExposure
from models.occupancy import OccupancyGrid
from models.occupancy_renderer import OccupancyRenderer
from tests.test_rendering import AABB, Ball, _camera


def test_a_new_correction_is_the_identity_and_interpolates_between_its_cells():
    exposure = TimeExposure(3)
    rgb = torch.rand(5, 3)
    times = torch.linspace(0, 1, 5)[:, None]
    assert torch.equal(exposure(rgb, times), rgb)
    with torch.no_grad():  # cells at t = 0, 0.5, 1; values of mean zero so that they are what the correction uses
        exposure.log_gain.copy_(torch.tensor([[0.3, 0.0, -0.3], [0.0, 0.0, 0.0], [-0.3, 0.0, 0.3]]))
        exposure.offset.copy_(torch.tensor([[0.1, 0.0, 0.0], [-0.2, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    gain, offset = exposure.at(torch.tensor([[0.0], [0.25], [1.0], [1.5]]))
    assert torch.allclose(gain[0], torch.tensor([0.3, 0.0, -0.3]).exp())
    assert torch.allclose(gain[1], torch.tensor([0.15, 0.0, -0.15]).exp())  # halfway between cells 0 and 1
    assert torch.allclose(offset[1], torch.tensor([-0.05, 0.0, 0.0]))
    assert torch.allclose(gain[3], gain[2]) and torch.allclose(offset[3], offset[2])  # clamped past t = 1


def test_the_correction_has_zero_mean_over_its_cells():
    """Adding a constant to every cell changes nothing: the field keeps the clip's average colour."""
    exposure = TimeExposure(4)
    with torch.no_grad():
        exposure.log_gain.normal_()
        exposure.offset.normal_()
    times = torch.rand(64, 1)
    before = exposure.at(times)
    with torch.no_grad():
        exposure.log_gain.add_(0.7)
        exposure.offset.add_(-0.2)
    after = exposure.at(times)
    assert torch.allclose(before[0], after[0], atol=1e-6) and torch.allclose(before[1], after[1], atol=1e-6)
    cells = exposure.at(torch.linspace(0, 1, 4)[:, None])
    assert torch.allclose(cells[0].log().mean(0), torch.zeros(3), atol=1e-6)
    assert torch.allclose(cells[1].mean(0), torch.zeros(3), atol=1e-6)


def test_fitting_recovers_a_known_exposure_drift():
    """Frames of two colours seen with a gain that drifts over the clip: fitted to them, the correction finds
    the drift (its departure from the clip's mean, which is all it can know) and no offset. Two colours tell a
    gain from an offset; the colours are free too, as a field's are."""
    torch.manual_seed(0)
    times = torch.rand(1024, 1)
    drift = torch.tensor([1.0, 0.5, -1.0])
    true_log_gain = 0.4 * (times - 0.3).abs() * drift  # a kink at t = 0.3, on a cell
    which = torch.randint(0, 2, (1024,))
    colours = torch.tensor([[0.6, 0.5, 0.4], [0.2, 0.3, 0.1]])
    observed = colours[which] * true_log_gain.exp()
    exposure = TimeExposure(11)
    base = torch.nn.Parameter(torch.full((2, 3), 0.5))
    optimizer = torch.optim.Adam([*exposure.parameters(), base], lr=1e-2)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, 0.998)
    for _ in range(2000):
        optimizer.zero_grad()
        loss = (exposure(base[which], times) - observed).square().mean()
        loss.backward()
        optimizer.step()
        schedule.step()
    assert float(loss.detach()) < 1e-7
    cells = torch.linspace(0, 1, 11)[:, None]
    truth = 0.4 * (cells - 0.3).abs() * drift
    gain, offset = exposure.at(cells)
    assert (gain.log() - (truth - truth.mean(0))).abs().max() < 0.01
    assert offset.abs().max() < 0.01


def test_the_occupancy_renderer_corrects_the_scene_light_at_a_time_not_the_background_and_its_layers_share_it():
    rays = image_rays(_camera(distance=8.0, size=8), 0, near=6.0, far=10.0).reshape(-1)
    ball = Ball(radius=1.0, sigma=5.0)
    grid = OccupancyGrid(AABB, resolution=16, dilate=True)
    plain = OccupancyRenderer(ball, grid, steps_per_cell=4.0)
    grid.update(lambda p, t: ball.density(p), plain.step_size, fraction=1.0)
    corrected = OccupancyRenderer(ball, grid, steps_per_cell=4.0, exposure_cells=2)
    with torch.no_grad():
        corrected.exposure.log_gain.copy_(torch.tensor([[-0.2] * 3, [0.2] * 3]))
        corrected.exposure.offset.copy_(torch.tensor([[0.0] * 3, [0.1] * 3]))
    background = torch.ones(3)
    at_end = rays.with_times(1.0)
    with torch.no_grad():
        reference = plain(at_end, randomized=False, background=background)
        out = corrected(at_end, randomized=False, background=background)
        layer = corrected.over(ball, own_grid=False)(at_end, randomized=False, background=background)
        untimed = corrected(rays, randomized=False, background=background)  # no time: nothing to correct
    scene = reference.rgb - (1 - reference.opacity) * background  # the composite before the background
    expected = scene * torch.tensor(0.2).exp() + 0.05 * reference.opacity + (1 - reference.opacity) * background
    assert float(reference.opacity.min()) < 0.05 and float(reference.opacity.max()) > 0.5  # ball and empty space
    assert torch.allclose(out.rgb, expected, atol=1e-5)
    assert torch.allclose(layer.rgb, out.rgb, atol=1e-6)
    assert torch.allclose(untimed.rgb, reference.rgb, atol=1e-6)
    assert set(dict(corrected.named_parameters())) == {"exposure.log_gain", "exposure.offset"}


def test_too_few_cells_are_refused():
    with pytest.raises(InputError, match="exposure_cells must be 0"):
        TimeExposure(1)
