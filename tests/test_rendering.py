"""Renderers on analytic fields: depth of a known surface, and the occupancy fast path against a dense reference."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from geometry import Cameras, RayBundle, image_rays, look_at
from geometry.boxes import ray_box_interval
from geometry.compositing import packed_weights
from geometry.errors import InputError
from models import fused
from models.field import FieldOutput, RadianceField
from models.occupancy import OccupancyGrid, bins_share
from models.occupancy_renderer import OccupancyRenderer
from models.registry import ModelConfig, build_model
from models.rendering import HierarchicalRenderer, render_chunked

AABB = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])


class Ball(RadianceField):
    """Density ``sigma`` inside a ball of radius ``r`` at the origin, colour from position (view-independent)."""

    def __init__(self, radius: float = 1.0, sigma: float = 200.0):
        super().__init__()
        self.radius, self.sigma = radius, sigma

    def forward(self, positions, viewdirs, times=None) -> FieldOutput:
        inside = positions.norm(dim=-1) < self.radius
        return FieldOutput(density=inside.float() * self.sigma, rgb=(positions.clamp(-1, 1) + 1) / 2)


def _camera(distance: float = 4.0, size: int = 16) -> Cameras:
    c2w = look_at(torch.tensor([0.0, 0.0, -distance]), torch.zeros(3), torch.tensor([0.0, -1.0, 0.0]))
    return Cameras.from_params(20.0, 20.0, size / 2, size / 2, size, size, c2w)


def test_hierarchical_renderer_finds_the_ball_surface_depth():
    cameras = _camera()
    rays = image_rays(cameras, 0, near=2.0, far=6.0)
    centre = rays.reshape(-1)[torch.tensor([8 * 16 + 8])]  # pixel (8, 8): nearly the optical axis
    coarse_only = HierarchicalRenderer(Ball(), None, 64, 0)
    both = HierarchicalRenderer(Ball(), Ball(), 64, 128)
    # the surface is at z-depth ~3 (4 - radius); a dense ball (sigma 200) stops the ray within ~0.01
    for renderer, tolerance in ((coarse_only, 4.0 / 64), (both, 0.02)):
        out = renderer(centre, randomized=False)
        assert abs(float(out.depth) - 3.0) < tolerance
        assert float(out.opacity) == pytest.approx(1.0, abs=1e-4)


def test_ray_box_interval_by_hand():
    o = torch.tensor([[0.0, 0.0, -4.0]])
    d = torch.tensor([[0.0, 0.0, 2.0]])  # |d| = 2: t counts half world units
    one = torch.ones(1, 1)
    rays = RayBundle(o, d, d / 2, one * 0.1, one * 10)
    t_in, t_out = ray_box_interval(rays, AABB)
    assert float(t_in) == pytest.approx(1.25) and float(t_out) == pytest.approx(2.75)  # z = -1.5 and 1.5


def test_occupancy_grid_marks_exactly_the_cells_the_ball_touches():
    grid = OccupancyGrid(AABB, resolution=12, threshold=0.01)
    ball = Ball(radius=0.7)
    for _ in range(8):  # random probe points: a few rounds reach most of each cell
        grid.update(lambda p, t: ball.density(p), step_size=0.05, fraction=1.0)
    centres = AABB[0] + (torch.stack(torch.meshgrid(*[torch.arange(12)] * 3, indexing="ij"), -1) + 0.5) * 0.25
    far_from_ball = centres.norm(dim=-1) > 0.7 + 0.25 * 3**0.5 / 2  # no point of the cell is inside the ball
    deep_inside = centres.norm(dim=-1) < 0.7 - 0.25 * 3**0.5 / 2
    assert not grid.occupied[0][far_from_ball].any() and grid.occupied[0][deep_inside].all()
    assert not grid.query(torch.tensor([[2.0, 0.0, 0.0]])).any()  # outside the box


def test_an_absolute_grid_empties_where_a_relative_one_keeps_the_cells_above_the_mean():
    """A faint haze (opacity up to 2e-3 a step, rising along x) alone: the default grid lowers its threshold to
    the mean opacity and keeps the denser half; with ``absolute`` the threshold of 0.01 stands and the grid
    empties. With a dense ball in the haze (mean opacity above 0.01) both keep the ball's cells alone."""
    ball = Ball(radius=0.7)
    haze = lambda p, t: 0.02 * (1 + p[..., 0] / 1.5)  # noqa: E731  below 1 - exp(-0.04 * 0.05) = 2e-3 a step
    with_ball = lambda p, t: torch.maximum(ball.density(p), haze(p, t))  # noqa: E731
    relative, absolute = OccupancyGrid(AABB, resolution=8), OccupancyGrid(AABB, resolution=8, absolute=True)
    for grid in (relative, absolute):
        grid.update(haze, step_size=0.05)
    assert 0.4 < relative.occupied_fraction() < 0.6 and not bool(absolute.occupied.any())
    assert bool(relative.query(AABB[1:] * 0.95).all()) and not relative.query(AABB[:1] * 0.95).any()
    for grid in (relative, absolute):
        torch.manual_seed(0)  # the same probe points in both
        grid.update(with_ball, step_size=0.05)
    assert bool(absolute.query(torch.zeros(1, 3)).all()) and 0 < absolute.occupied_fraction() < 0.5
    assert torch.equal(absolute.occupied, relative.occupied)
    assert not absolute.query(AABB[1:] * 0.95).any()  # a corner cell: haze only


def test_occupancy_renderer_matches_a_dense_reference_on_an_analytic_field():
    cameras = _camera(size=12)
    rays = image_rays(cameras, 0, near=2.0, far=6.0)
    ball = Ball(radius=1.0, sigma=5.0)  # semi-transparent: the integral matters, not just the surface
    background = torch.ones(3)
    reference = render_chunked(HierarchicalRenderer(ball, None, 2048, 0), rays, 4096, background)
    errors = {}
    for dilate in (True, False):
        grid = OccupancyGrid(AABB, resolution=32, dilate=dilate)
        fast = OccupancyRenderer(ball, grid, steps_per_cell=8.0)
        for _ in range(4):
            grid.update(lambda p, t: ball.density(p), fast.step_size, fraction=1.0)
        out = render_chunked(fast, rays, 4096, background)
        errors[dilate] = (out.rgb - reference.rgb).abs()
        # it skipped work: far fewer field queries than a dense march through the whole box
        samples = fast(rays.reshape(-1), randomized=False).samples_per_ray
        assert float(samples.mean()) < 0.5 * fast.max_samples
    # conservative (dilated) skipping matches the reference everywhere; plain skipping may miss grazing rims
    # (a few pixels whose ray crosses only a sliver of a cell) but nowhere else
    assert errors[True].max() < 0.02
    assert float((errors[False] > 0.02).float().mean()) < 0.1


def test_a_render_marches_at_its_own_step_and_training_at_trainings():
    """``render_steps_per_cell``: a forward without gradients marches that many steps a cell (the samples a ray
    scale with it) and integrates the semi-transparent ball closer to a dense reference than at training's
    coarse step; with gradients it marches training's step, sample for sample; set to training's own count it
    renders what None does."""
    rays = image_rays(_camera(size=12), 0, near=2.0, far=6.0)
    ball, background = Ball(radius=1.0, sigma=5.0), torch.ones(3)
    reference = render_chunked(HierarchicalRenderer(ball, None, 2048, 0), rays, 4096, background)
    grid = OccupancyGrid(AABB, resolution=16, dilate=True)
    coarse = OccupancyRenderer(ball, grid, steps_per_cell=1.0)
    grid.update(lambda p, t: ball.density(p), coarse.step_size, fraction=1.0)
    fine = OccupancyRenderer(ball, grid, steps_per_cell=1.0, render_steps_per_cell=8.0)
    same = OccupancyRenderer(ball, grid, steps_per_cell=1.0, render_steps_per_cell=1.0)
    assert fine.render_step_size == pytest.approx(coarse.step_size / 8) and fine.step_size == coarse.step_size
    flat = rays.reshape(-1)
    with torch.no_grad():
        images = {name: render_chunked(r, rays, 4096, background) for name, r in
                  (("coarse", coarse), ("fine", fine), ("same", same))}
        marched = {name: float(r(flat, randomized=False).marched_per_ray[0, 0]) for name, r in
                   (("coarse", coarse), ("fine", fine))}
    assert 7.0 < marched["fine"] / marched["coarse"] < 9.0
    assert torch.equal(images["same"].rgb, images["coarse"].rgb)
    errors = {name: (image.rgb - reference.rgb).abs() for name, image in images.items()}
    assert float(errors["fine"].max()) < 0.5 * float(errors["coarse"].max())
    assert float(errors["fine"].mean()) < 0.25 * float(errors["coarse"].mean())
    with torch.enable_grad():
        torch.manual_seed(3)
        trained_fine = fine(flat, randomized=True, background=background)
        torch.manual_seed(3)
        trained_coarse = coarse(flat, randomized=True, background=background)
    assert torch.equal(trained_fine.marched_per_ray, trained_coarse.marched_per_ray)
    assert torch.equal(trained_fine.rgb, trained_coarse.rgb)


@pytest.mark.parametrize("sigma", [5.0, 200.0])
def test_early_termination_changes_the_image_by_less_than_its_threshold(sigma):
    """The training path (field on every sample with T > eps) and the rendering path (colour only where the
    weight > eps) agree with marching without early termination, for a soft and a nearly opaque ball."""
    rays = image_rays(_camera(size=12), 0, near=2.0, far=6.0).reshape(-1)
    ball = Ball(radius=1.0, sigma=sigma)
    background = torch.ones(3)
    outputs = {}
    # one grid for both (its probes are random: two grids would differ at the rims, not by termination)
    grid = OccupancyGrid(AABB, resolution=16, dilate=True)
    grid.update(lambda p, t: ball.density(p), OccupancyRenderer(ball, grid, steps_per_cell=8.0).step_size, fraction=1.0)
    for name, early_stop in (("off", 0.0), ("on", 1e-4)):
        renderer = OccupancyRenderer(ball, grid, steps_per_cell=8.0, early_stop=early_stop)
        with torch.enable_grad():
            outputs[name, "train"] = renderer(rays, randomized=False, background=background)
        with torch.no_grad():
            outputs[name, "render"] = renderer(rays, randomized=False, background=background)
    reference = outputs["off", "render"]
    for key, out in outputs.items():
        assert (out.rgb - reference.rgb).abs().max() < 2e-3, key
        assert (out.opacity - reference.opacity).abs().max() < 1e-3, key
    if sigma == 200.0:  # opaque: termination skips the inside of the ball
        marched = {k: float(outputs[k, "train"].marched_per_ray[0]) for k in ("off", "on")}
        assert marched["on"] < 0.6 * marched["off"]  # measured: 36 against 71 samples per ray


def test_grids_saved_before_the_time_axis_still_load():
    grid = OccupancyGrid(AABB, resolution=8)
    old = {k: (v[0] if k in ("density", "occupied") else v) for k, v in grid.state_dict().items()}  # [R, R, R]
    old["occupied"][2:5] = False
    fresh = OccupancyGrid(AABB, resolution=8)
    fresh.load_state_dict(old)
    assert fresh.occupied.shape == (1, 8, 8, 8) and not fresh.occupied[0, 3].any() and fresh.occupied[0, 6].all()


def test_refreshed_occupancy_is_the_opacity_above_the_threshold_or_the_mean_by_hand():
    """Against the rule written out: a cell is occupied where never probed or where its opacity over a step
    exceeds min(threshold, the mean opacity of the probed cells); with time bins, each bin's cells dilated by
    one within the union of the bins."""
    g = torch.Generator().manual_seed(3)
    for time_bins, scale, dilate_bins in ((1, 1.0, True), (1, 0.01, True), (3, 0.01, True), (3, 0.01, False)):
        grid = OccupancyGrid(AABB, resolution=6, time_bins=time_bins, dilate_bins=dilate_bins)
        grid.density = torch.rand(grid.density.shape, generator=g).pow(8) * scale * 40
        grid.density[torch.rand(grid.density.shape, generator=g) < 0.1] = -1.0  # never probed
        grid.refresh_occupancy(step_size=0.05)
        known = grid.density >= 0
        alpha = 1 - torch.exp(-grid.density.clamp(min=0) * 0.05)
        threshold = min(0.01, float(alpha[known].mean()))
        want = ~known | (alpha > threshold)
        if time_bins > 1 and dilate_bins:
            union = want.any(dim=0)
            grown = want.clone()
            for b, x, y, z in want.nonzero().tolist():  # each occupied cell's 26 neighbours, in its own bin
                grown[b, max(x - 1, 0):x + 2, max(y - 1, 0):y + 2, max(z - 1, 0):z + 2] = True
            want = grown & union
        assert (threshold < 0.01) == (scale < 1)  # both branches of the rule are taken
        assert torch.equal(grid.occupied, want), (time_bins, dilate_bins)


def test_a_time_binned_refresh_probes_the_cells_occupied_at_any_time_in_every_bin_and_the_others_once():
    grid = OccupancyGrid(AABB, resolution=8, time_bins=4)
    assert torch.equal(grid.probed_cells(), torch.arange(4 * 8**3))  # never probed: every cell of every bin
    grid.density = torch.zeros_like(grid.density)
    occupied = torch.zeros_like(grid.occupied)
    occupied[1, 2:4, 2:4, 2:4] = True  # 8 cells in bin 1, 1 cell in bin 3
    occupied[3, 6, 6, 6] = True
    grid.occupied = occupied
    torch.manual_seed(0)
    flat = grid.probed_cells(fraction=1.0)
    assert flat.unique().numel() == flat.numel()  # each once
    bins, spatial = flat // 8**3, flat % 8**3
    anywhen = occupied.any(dim=0).view(-1)
    for cell in anywhen.nonzero()[:, 0].tolist():  # the union's cells at every bin
        assert sorted(bins[spatial == cell].tolist()) == [0, 1, 2, 3]
    others = spatial[~anywhen[spatial]]
    assert torch.equal(others.sort().values, (~anywhen).nonzero()[:, 0])  # every other cell, at one bin
    assert flat.numel() == 8**3 + 3 * 9  # the union grid's probes, plus the union's cells at three more bins
    part = grid.probed_cells(fraction=0.25)
    union_cells = anywhen.nonzero()[:, 0].tolist()
    assert all(int(((part % 8**3) == cell).sum()) == 4 for cell in union_cells)  # the union's cells always
    assert 128 - 9 <= part.numel() - 4 * 9 <= 128  # and a quarter of all cells drawn, less those of the union


class Crossing(RadianceField):
    """A ball of radius 0.3 crossing the box along x over the clip (centre at x = -0.9 + 1.8 t)."""

    def forward(self, positions, viewdirs, times=None) -> FieldOutput:
        return FieldOutput(density=self.density(positions, times), rgb=(positions.clamp(-1, 1) + 1) / 2)

    def density(self, positions, times=None):
        centre = torch.zeros_like(positions)
        centre[..., 0] = -0.9 + 1.8 * (0.5 if times is None else times[..., 0])
        return ((positions - centre).norm(dim=-1) < 0.3).float() * 10.0


def test_a_time_binned_grid_keeps_each_stretchs_content_and_drops_where_it_is_at_other_times():
    """After some refreshes each bin holds every cell whose centre is inside the ball at the middle of its
    stretch, none where the ball is at the clip's other end, and far fewer cells than the clip's union."""
    field = Crossing()
    binned, union = OccupancyGrid(AABB, resolution=20, time_bins=4), OccupancyGrid(AABB, resolution=20)
    torch.manual_seed(0)
    for _ in range(60):  # a cell at the ball's side holds it over part of its volume and part of the stretch
        binned.update(field.density, step_size=0.05)
        union.update(field.density, step_size=0.05)
    centres = (AABB[0] + (torch.stack(torch.meshgrid(*[torch.arange(20)] * 3, indexing="ij"), -1) + 0.5) * 0.15
               ).reshape(-1, 3)

    def inside(t: float) -> Tensor:
        return field.density(centres, torch.full((20**3, 1), t)).reshape(20, 20, 20) > 0

    for b in range(4):
        assert bool(binned.occupied[b][inside((b + 0.5) / 4)].all()), b
    assert not bool(binned.occupied[0][inside(1.0)].any()) and not bool(binned.occupied[3][inside(0.0)].any())
    assert bool(union.occupied[0][inside(0.125) | inside(0.875)].all())
    assert int(binned.occupied[0].sum()) < 0.5 * int(union.occupied[0].sum())


def test_bins_share_is_the_mean_bins_cells_over_the_unions_by_hand():
    occupied = torch.zeros(2, 4, 4, 4, dtype=torch.bool)
    occupied[0, 0, 0, :3] = True  # 3 cells in bin 0, 1 of them and 1 more in bin 1: a union of 4
    occupied[1, 0, 0, 2:4] = True
    assert bins_share(occupied, occupied.any(dim=0)) == (3 + 2) / (2 * 4)
    assert bins_share(torch.zeros_like(occupied), torch.zeros(4, 4, 4, dtype=torch.bool)) == 1.0


def test_time_bins_take_their_union_only_while_they_hold_more_than_merge_share_of_it():
    """A ball crossing the box: each of 4 bins holds well under the clip's union (0.57 of it), so a merge share of
    0.9 keeps the bins as they are and one of 0.1 gives every bin the union; a ball at rest fills every bin with
    the union, which 0.9 then merges (the same cells either way)."""
    results = {}
    for name, field in (("crossing", Crossing()), ("still", Ball(radius=0.5))):
        for share in (None, 0.1, 0.9):
            grid = OccupancyGrid(AABB, resolution=20, time_bins=4, merge_share=share)
            torch.manual_seed(0)
            for _ in range(30):
                grid.update(lambda p, t: field.density(p, t) if name == "crossing" else field.density(p),
                            step_size=0.05)
            results[name, share] = grid
    crossing = results["crossing", None].occupied
    union = crossing.any(dim=0)
    assert bins_share(crossing, union) < 0.7
    assert not results["crossing", 0.9].merged and torch.equal(results["crossing", 0.9].occupied, crossing)
    merged = results["crossing", 0.1]
    assert merged.merged and all(torch.equal(merged.occupied[b], union) for b in range(4))
    assert merged.occupied_fraction() > results["crossing", None].occupied_fraction()
    still = results["still", None].occupied
    assert bins_share(still, still.any(dim=0)) > 0.9 and results["still", 0.9].merged
    assert torch.equal(results["still", 0.9].occupied, still.any(dim=0).expand_as(still))
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="merge_share"):
            OccupancyGrid(AABB, resolution=4, time_bins=2, merge_share=bad)
        with pytest.raises(InputError, match="time_bins_merge must lie in"):  # the preset's setting: one line
            build_model(ModelConfig("fastdyn", overrides={"time_bins_merge": bad}), AABB)
    for overrides in ({"time_bins_merge": 0.6}, {"time_bins_merge": None}):  # a value and "never" reach the grid
        assert build_model(ModelConfig("fastdyn", overrides=overrides), AABB).grid.merge_share == \
            overrides["time_bins_merge"]


def test_a_one_bin_grid_loads_into_every_bin_with_its_densities_unknown():
    grid = OccupancyGrid(AABB, resolution=8)
    ball = Ball(radius=0.7)
    grid.update(lambda p, t: ball.density(p), step_size=0.05)
    binned = OccupancyGrid(AABB, resolution=8, time_bins=3)
    binned.load_state_dict(grid.state_dict())
    assert binned.occupied.shape == (3, 8, 8, 8) and not bool(grid.occupied.all())
    assert all(torch.equal(binned.occupied[b], grid.occupied[0]) for b in range(3))
    assert bool((binned.density < 0).all())  # unknown: the next refresh probes every cell of every bin
    assert binned.probed_cells().numel() == 3 * 8**3


class Blobs(RadianceField):
    """A few small dense balls, each at its own place at each time (empty space around them to skip)."""

    centres = torch.tensor([[0.6, -0.4, 0.2], [-0.7, 0.5, -0.3], [0.1, 0.8, 0.9]])

    def forward(self, positions, viewdirs, times=None) -> FieldOutput:
        return FieldOutput(density=self.density(positions, times), rgb=(positions.clamp(-1, 1) + 1) / 2)

    def density(self, positions, times=None):
        shift = torch.zeros(3) if times is None else (times - 0.5) * torch.tensor([0.8, 0.0, 0.0])
        distance = (positions[..., None, :] - shift[..., None, :] - self.centres).norm(dim=-1).amin(dim=-1)
        return (distance < 0.3).float() * 10.0


def _random_rays(count: int, seed: int, times: bool) -> RayBundle:
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(count, 3, generator=g) * 2.5  # many start outside the box, some miss it
    directions = torch.nn.functional.normalize(torch.randn(count, 3, generator=g) * 0.3 - origins * 0.3, dim=-1)
    directions = directions * (0.5 + torch.rand(count, 1, generator=g))  # not unit: t is not world length
    one = torch.ones(count, 1)
    return RayBundle(origins, directions, torch.nn.functional.normalize(directions, dim=-1), one * 0.0, one * 20.0,
                     torch.rand(count, 1, generator=g) if times else None)


@pytest.mark.parametrize("time_bins", [1, 3])
@pytest.mark.parametrize("steps_per_cell", [1.0, 2.0, 3.0])
def test_empty_space_skipping_marches_exactly_the_samples_of_a_step_by_step_march(time_bins, steps_per_cell):
    field = Blobs()
    grid = OccupancyGrid(AABB, resolution=40, time_bins=time_bins)
    step = OccupancyRenderer(field, grid, steps_per_cell=steps_per_cell, skip_factor=0)
    for _ in range(3):
        grid.update(field.density, step.step_size, fraction=1.0)
    assert 0.005 < grid.occupied_fraction() < 0.2  # mostly empty: there is something to skip
    rays = _random_rays(1000, seed=int(steps_per_cell * 10 + time_bins), times=time_bins > 1)
    reference = None
    for factor in (0, 2, 4, 5):
        renderer = OccupancyRenderer(field, grid, steps_per_cell=steps_per_cell, skip_factor=factor)
        renderer.use_kernel = False  # the tensor march, whose skipping this is (the kernel's: the next test)
        torch.manual_seed(0)  # the same jitter
        marched = renderer.march(rays, randomized=True)
        if reference is None:
            reference = marched
            assert marched[0].numel() > 500, marched[0].numel()
            continue
        assert renderer.skip_block > 1
        for got, want in zip(marched[:3], reference[:3]):  # samples and densities (no features were asked for)
            assert torch.equal(got, want), factor


def _kept(renderer: OccupancyRenderer, marched) -> tuple[torch.Tensor, ...]:
    """The samples of a march that a later pass keeps (transmittance above early_stop), with their densities."""
    ray_ids, t, sigma, _ = marched
    _, transmittance, _ = packed_weights(sigma, torch.full_like(t, renderer.step_size), ray_ids)
    keep = transmittance > renderer.early_stop
    return ray_ids[keep], t[keep], sigma[keep]


@pytest.mark.skipif(not fused.available(), reason="the compiled kernels are not built here (no C++ compiler)")
@pytest.mark.parametrize("time_bins", [1, 3])
@pytest.mark.parametrize("steps_per_cell", [1.0, 3.0])
@pytest.mark.parametrize("skip_factor", [0, 4])
def test_the_compiled_march_gives_the_tensor_marchs_samples_and_image(time_bins, steps_per_cell, skip_factor):
    """To the bit: without early stopping every sample; with it, every sample a later pass keeps (the kernel's
    rounds may look a few samples further along a stopped ray, which that pass drops), and the same image in
    training and rendering."""
    field = Blobs()
    grid = OccupancyGrid(AABB, resolution=40, time_bins=time_bins)
    renderer = OccupancyRenderer(field, grid, steps_per_cell=steps_per_cell, skip_factor=skip_factor)
    for _ in range(3):
        grid.update(field.density, renderer.step_size, fraction=1.0)
    rays = _random_rays(1000, seed=int(steps_per_cell * 10 + time_bins) + 1, times=time_bins > 1)
    results = {}
    for kernel in (True, False):
        renderer.use_kernel = kernel
        for early_stop in (0.0, 1e-4):
            renderer.early_stop = early_stop
            torch.manual_seed(0)  # the same jitter
            results[kernel, early_stop, "march"] = renderer.march(rays, randomized=True)
            for name, grad in (("train", True), ("render", False)):
                with torch.set_grad_enabled(grad):
                    results[kernel, early_stop, name] = renderer(rays, randomized=False, background=torch.ones(3))
    every, reference = results[True, 0.0, "march"], results[False, 0.0, "march"]
    assert every[0].numel() > 500 and every[2] is None
    assert torch.equal(every[0], reference[0]) and torch.equal(every[1], reference[1])
    renderer.early_stop = 1e-4
    got, want = _kept(renderer, results[True, 1e-4, "march"]), _kept(renderer, results[False, 1e-4, "march"])
    assert want[0].numel() > 300 and all(torch.equal(a, b) for a, b in zip(got, want))
    for early_stop in (0.0, 1e-4):
        for name in ("train", "render"):
            a, b = results[True, early_stop, name], results[False, early_stop, name]
            for value in ("rgb", "depth", "opacity"):
                assert torch.equal(getattr(a, value), getattr(b, value)), (early_stop, name, value)


@pytest.mark.skipif(not fused.available(), reason="the compiled kernels are not built here (no C++ compiler)")
def test_a_predicted_stop_ends_the_kernels_round_that_many_samples_later_by_hand():
    """One ray along x through a 4^3 grid, every cell occupied at density 1 and each kept sample adding 0.5 to
    the predicted depth: from depth 0 the stop at 2 is predicted at the 4th sample, so slack 3 ends the round
    at the 7th; from depth 1.5 at the 1st (4 samples). Never-probed cells (-1) predict nothing. The samples are
    the first of the round without prediction, and the ray is not done."""
    origins, directions = torch.tensor([[-2.0, 0.1, 0.1]]), torch.tensor([[1.0, 0.0, 0.0]])
    path = (origins, directions, torch.tensor([0.5]), torch.tensor([3.5]), torch.tensor([0.1]), torch.tensor([0.5]))
    occupied = torch.ones(1, 4, 4, 4, dtype=torch.bool)
    ray, first, bins = torch.tensor([0]), torch.tensor([0]), torch.tensor([0])
    box = AABB

    def march(density=None, depth=0.0, slack=3):
        return fused.march(*path, ray, first, bins, occupied, box, 30, 16, density=density,
                           depth=torch.tensor([depth], dtype=torch.float64), stop_depth=2.0, step_size=0.5,
                           slack=slack)

    plain = march()
    assert plain[1].numel() == 16 and int(plain[3][0]) == 16
    for density, depth, slack, kept in ((1.0, 0.0, 3, 7), (1.0, 1.5, 3, 4), (1.0, 0.0, 0, 4), (1.0, 0.0, 20, 16),
                                        (-1.0, 0.0, 3, 16)):
        rows, t, points, next_step, done = march(torch.full((1, 4, 4, 4), density), depth, slack)
        assert t.numel() == kept and torch.equal(t, plain[1][:kept]) and torch.equal(points, plain[2][:kept])
        assert int(next_step[0]) == kept and not bool(done[0])


class DenseBlobs(Blobs):
    """The blobs, opaque: a ray through one's middle stops inside it."""

    def density(self, positions, times=None):
        return super().density(positions, times) * 20.0


@pytest.mark.skipif(not fused.available(), reason="the compiled kernels are not built here (no C++ compiler)")
@pytest.mark.parametrize("field, time_bins", [(Ball(radius=0.8), 1), (DenseBlobs(), 3)])
def test_predicted_stops_march_fewer_samples_and_keep_every_sample_and_the_image(field, time_bins):
    """Rounds ended where the grid predicts a ray's stop (rendering only): fewer samples marched (those behind
    the surfaces), every sample a later pass keeps the same, and the same image in training and rendering,
    through the trained grid and through a render's refined one; training marches full rounds."""
    grid = OccupancyGrid(AABB, resolution=40, time_bins=time_bins)
    renderer = OccupancyRenderer(field, grid, steps_per_cell=2.0, skip_factor=4)
    for _ in range(3):
        grid.update(field.density, renderer.step_size, fraction=1.0)
    rays = _random_rays(2000, seed=11, times=time_bins > 1)
    images = [("train", True, grid), ("render", False, grid)]
    if time_bins > 1:
        images.append(("refined", False, renderer.image_grid(0.3)))  # one time's grid for rays at any time: a
        # picture of nothing, but the same one with or without predicted stops
    results = {}
    for slack in (None, 0, 4):
        renderer.predict_slack = slack
        torch.manual_seed(0)  # the same jitter
        with torch.no_grad():
            results[slack, "march"] = renderer.march(rays, randomized=True)
        torch.manual_seed(0)
        results[slack, "training march"] = renderer.march(rays, randomized=True)
        for name, grad, through in images:
            with torch.set_grad_enabled(grad):
                results[slack, name] = renderer(rays, randomized=False, background=torch.ones(3), grid=through)
    want = _kept(renderer, results[None, "march"])
    stopped = int((results[None, "render"].opacity > 1 - renderer.early_stop).sum())
    assert stopped > 150, stopped  # enough rays stop for the prediction to matter (measured: 195 of the blobs)
    for slack in (0, 4):
        got = _kept(renderer, results[slack, "march"])
        assert all(torch.equal(a, b) for a, b in zip(got, want))
        marched, before = results[slack, "march"][0].numel(), results[None, "march"][0].numel()
        assert marched < 0.9 * before, (slack, marched, before)
        assert torch.equal(results[slack, "training march"][1], results[None, "training march"][1])
        for name, _, _ in images:
            a, b = results[slack, name], results[None, name]
            for value in ("rgb", "depth", "opacity"):
                torch.testing.assert_close(getattr(a, value), getattr(b, value), rtol=0, atol=1e-6)


def test_coarse_blocks_are_empty_only_with_nothing_occupied_within_the_factor():
    g = torch.Generator().manual_seed(3)
    grid = OccupancyGrid(AABB, resolution=24)
    grid.occupied = torch.rand(1, 24, 24, 24, generator=g) > 0.995
    points = torch.rand(4000, 3, generator=g) * 4 - 2  # also outside the box
    free = ~grid.query_coarse(points, None, 3)
    assert free.any() and (~free).any()
    cells = grid.occupied[0].nonzero().float()  # [K, 3] occupied cell indices
    index, _ = grid.cell_index(points[free])  # clamped into the box, as the march's samples are
    gap = (index[:, None].float() - cells[None]).abs().amax(dim=-1)  # per axis, in cells
    assert bool((gap > 3).all())  # every occupied cell is more than `factor` cells away along some axis


def test_a_renderers_losses_are_its_named_terms_times_their_weights():
    from models.rendering import LossConfig, RenderOutput

    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    renderer = build_model(ModelConfig("fast", "small", {"tv_weight": 0.5}), box)
    target = torch.full((4, 3), 0.5)
    output = RenderOutput(torch.zeros(4, 3), torch.zeros(4, 1), torch.zeros(4, 1), coarse_rgb=torch.ones(4, 3))
    losses = renderer.losses(output, target)
    tv = renderer.field.regularizers({"tv"})["tv"]
    # rgb: (0 - 0.5)^2 = 0.25; coarse: (1 - 0.5)^2 = 0.25 at weight 1; tv at weight 0.5
    assert set(losses) == {"rgb", "coarse_rgb", "tv"}
    torch.testing.assert_close(losses["rgb"], torch.tensor(0.25))
    torch.testing.assert_close(losses["coarse_rgb"], torch.tensor(0.25))
    torch.testing.assert_close(losses["tv"], 0.5 * tv)
    renderer.loss = LossConfig(rgb=2.0, coarse_rgb=0.0)  # no regulariser, no coarse term
    assert set(renderer.losses(output, target)) == {"rgb"}
    torch.testing.assert_close(renderer.losses(output, target)["rgb"], torch.tensor(0.5))


def test_a_dynamic_fields_space_time_plane_tv_is_a_named_loss_at_its_preset_weight():
    from models.rendering import RenderOutput

    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    renderer = build_model(ModelConfig("fastdyn", "small", {"time_tv_weight": 0.25}), box)
    with torch.no_grad():  # the planes start at 1 everywhere (no variation): move them
        for planes in renderer.field.time_planes.planes:
            planes.add_(0.1 * torch.randn_like(planes))
    output = RenderOutput(torch.zeros(4, 3), torch.zeros(4, 1), torch.zeros(4, 1))
    losses = renderer.losses(output, torch.zeros(4, 3))
    tv = renderer.field.time_planes.total_variation()
    assert float(tv) > 0
    torch.testing.assert_close(losses["time_tv"], 0.25 * tv)
    assert "time_tv" not in build_model(ModelConfig("fastdyn", "small"), box).losses(output, torch.zeros(4, 3))


@pytest.mark.parametrize("dynamic", [False, True])
def test_rendering_shades_from_the_density_pass_features_as_a_second_lookup_would(dynamic):
    """Rendering reuses the density pass's plane features for the colour (FastField.from_geometry): the image is
    the one a second full field query gives (only the matmuls' batch differs: float rounding)."""
    from models.fast import FastField, FastFieldConfig

    torch.manual_seed(0)
    field = FastField(FastFieldConfig(resolutions=(16, 32), time_resolution=6 if dynamic else None,
                                      density_bias=0.5), AABB)
    with torch.no_grad():  # planes away from their start (1 for the time planes), so time and space both matter
        for p in field.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    grid = OccupancyGrid(AABB, resolution=16)
    grid.update(field.density, 0.05)
    rays = _random_rays(600, seed=4, times=dynamic)
    shortcut, plain = OccupancyRenderer(field, grid), OccupancyRenderer(field, grid)
    plain.shade_from_density_pass = False
    with torch.no_grad():
        fast, slow = shortcut(rays, randomized=False), plain(rays, randomized=False)
        assert shortcut.march(rays, False, keep=field.density_and_geometry)[3] is not None  # the shortcut was taken
    assert float(fast.opacity.max()) > 0.5  # something was rendered
    for name in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(getattr(fast, name), getattr(slow, name), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dynamic", [False, True])
def test_a_training_step_takes_the_density_pass_plane_features_with_the_same_loss_and_gradients(dynamic):
    """Training hands the density pass's plane features to the pass with gradients (FastField.forward's
    ``encoding``) instead of looking the planes up again: the same colour and, through the fused kernel's
    backward, the same gradient of every parameter as the second lookup gives."""
    from models import fused
    from models.fast import FastField, FastFieldConfig

    if not fused.available():
        pytest.skip("the fused kernel is not built here: training looks the planes up again")
    torch.manual_seed(0)
    field = FastField(FastFieldConfig(resolutions=(16, 32), time_resolution=6 if dynamic else None,
                                      density_bias=0.5), AABB)
    with torch.no_grad():
        for p in field.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    grid = OccupancyGrid(AABB, resolution=16)
    grid.update(field.density, 0.05)
    rays = _random_rays(600, seed=5, times=dynamic)
    planes = list(field.encoding.planes) + ([] if field.time_planes is None else list(field.time_planes.planes))
    results = []
    for reuse in (True, False):
        renderer = OccupancyRenderer(field, grid)
        renderer.reuse_encoding = reuse
        assert (renderer._density_pass_features(rays) is not None) == reuse
        field.zero_grad()
        out = renderer(rays, randomized=False)
        (out.rgb.square().sum() + out.depth.sum()).backward()
        results.append((out.rgb.detach(), [p.grad.clone() for p in field.parameters()]))
    (rgb, grads), (rgb_again, grads_again) = results
    assert float(rgb.std()) > 0.01  # an image with content
    torch.testing.assert_close(rgb, rgb_again, atol=1e-6, rtol=1e-6)
    assert all(float(p.grad.abs().max()) > 0 for p in planes)  # every plane level got a gradient
    for g, g_again in zip(grads, grads_again):
        torch.testing.assert_close(g, g_again, atol=1e-6, rtol=1e-5)


class SoftBlobs(Blobs):
    """:class:`Blobs` with soft edges, a faint fog between them and learnable density scale and colour."""

    def __init__(self):
        super().__init__()
        self.log_scale = torch.nn.Parameter(torch.zeros(()))
        self.colour = torch.nn.Linear(3, 3)

    def forward(self, positions, viewdirs, times=None) -> FieldOutput:
        return FieldOutput(density=self.density(positions, times), rgb=torch.sigmoid(self.colour(positions)))

    def density(self, positions, times=None):
        distance = (positions[..., None, :] - self.centres).norm(dim=-1).amin(dim=-1)
        return self.log_scale.exp() * (30.0 * torch.sigmoid((0.3 - distance) * 40) + 1e-3)


def test_training_on_the_weighted_samples_only_keeps_the_image_and_gradient_within_the_dropped_weight():
    """``train_min_weight``: the pass with gradients sees only the samples whose density-pass weight exceeds it.
    Each dropped sample's whole contribution (its colour, and the light its density takes from those behind) is
    bounded by its weight, so the image moves by at most twice the dropped weight a ray, and the gradient
    barely."""
    torch.manual_seed(0)
    field = SoftBlobs()
    grid = OccupancyGrid(AABB, resolution=16)
    grid.update(field.density, 0.05)
    rays = _random_rays(2000, seed=6, times=False)
    target = torch.rand(2000, 3, generator=torch.Generator().manual_seed(1))
    outputs, grads = [], []
    for threshold in (0.0, 1e-2):
        renderer = OccupancyRenderer(field, grid, train_min_weight=threshold)
        field.zero_grad()
        out = renderer(rays, randomized=False)
        renderer.losses(out, target)["rgb"].backward()
        outputs.append((out.rgb.detach(), out.opacity.detach(), float(out.samples_per_ray.sum())))
        grads.append(torch.cat([p.grad.flatten() for p in field.parameters()]))
    (rgb, opacity, samples), (weighted_rgb, _, weighted_samples) = outputs
    assert float(opacity.max()) > 0.9  # the blobs are there
    assert weighted_samples < 0.8 * samples  # samples were dropped
    with torch.no_grad():  # per ray, the weight of the samples the second pass dropped
        renderer = OccupancyRenderer(field, grid)
        ids, t, sigma, _ = renderer.march(rays, False)
        w, T, _ = packed_weights(sigma, torch.full_like(t, renderer.step_size), ids)
        dropped = (T > renderer.early_stop) & (w <= 1e-2)
        lost = w.new_zeros(2000).index_add_(0, ids, w * dropped)
    assert float(lost.max()) > 0  # some ray lost a sample
    assert bool(((weighted_rgb - rgb).abs().max(-1).values <= 2 * lost + 1e-6).all())
    cosine = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    assert float(cosine) > 0.999


def test_a_render_shades_only_the_samples_above_its_least_weight_and_moves_by_at_most_their_weight():
    """``shade_min_weight``: a render runs the colour only where a sample's weight exceeds it (the density, the
    opacity and the depth are the density pass's, unchanged). A dropped sample's colour in [0, 1] counted with its
    weight, so each pixel moves by at most the weight its ray dropped."""
    torch.manual_seed(0)
    field = SoftBlobs()
    grid = OccupancyGrid(AABB, resolution=16)
    grid.update(field.density, 0.05)
    rays = _random_rays(2000, seed=6, times=False)
    renderer = OccupancyRenderer(field, grid)
    assert renderer.shade_min_weight == renderer.early_stop  # the default: every sample a render counts
    with torch.no_grad():
        full = renderer(rays, randomized=False)
        renderer.shade_min_weight = 1e-2
        fewer = renderer(rays, randomized=False)
        ids, t, sigma, _ = renderer.march(rays, False)
        w, _, _ = packed_weights(sigma, torch.full_like(t, renderer.step_size), ids)
        lost = w.new_zeros(2000).index_add_(0, ids, w * ((w > renderer.early_stop) & (w <= 1e-2)))
    assert float(full.opacity.max()) > 0.9 and float(lost.max()) > 0  # the blobs are there; some ray lost a sample
    assert float(fewer.samples_per_ray.sum()) < 0.8 * float(full.samples_per_ray.sum())
    assert torch.equal(fewer.opacity, full.opacity) and torch.equal(fewer.depth, full.depth)
    assert bool(((full.rgb - fewer.rgb).abs().max(-1).values <= lost + 1e-6).all())


def _one_time(rays: RayBundle, time: float | None) -> RayBundle:
    """``rays`` all at ``time`` (None: no times), as the rays of one rendered image are."""
    times = None if time is None else torch.full_like(rays.near, time)
    return RayBundle(rays.origins, rays.directions, rays.viewdirs, rays.near, rays.far, times)


def _union_grid(field: RadianceField, step_size: float) -> OccupancyGrid:
    """A grid as training leaves a dynamic one (one time bin): probed at many times, the union of them."""
    grid = OccupancyGrid(AABB, resolution=20)
    torch.manual_seed(1)
    for _ in range(12):
        grid.update(field.density, step_size, fraction=1.0)
    return grid


def test_a_refined_grid_keeps_the_cells_with_content_at_its_time_and_no_cell_the_grid_has_empty():
    field = Blobs()
    step_size = 3.0 / 20 / 2
    grid = _union_grid(field, step_size)
    refined = grid.refined(field.density, step_size, 1e-4, time=0.0)
    assert refined.resolution == 40 and refined.occupied.shape == (1, 40, 40, 40)
    within = grid.occupied[0].repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
    assert not bool((refined.occupied[0] & ~within).any())  # never a cell the trained grid has empty
    assert torch.equal(refined.occupied_aabb, grid.occupied_aabb)  # marches start where they did
    centres = AABB[0] + (torch.stack(torch.meshgrid(*[torch.arange(40)] * 3, indexing="ij"), -1) + 0.5) * (3.0 / 40)
    at_zero = field.density(centres.reshape(-1, 3), torch.zeros(40**3, 1)).reshape(40, 40, 40) > 0
    at_one = field.density(centres.reshape(-1, 3), torch.ones(40**3, 1)).reshape(40, 40, 40) > 0
    assert bool(refined.occupied[0][at_zero & within].all())  # every cell whose centre holds content at t = 0
    assert int(refined.occupied.sum()) < 0.5 * int(within.sum())  # most of the union is dropped
    assert not bool(refined.occupied[0][at_one & ~at_zero].any())  # where the blobs are at t = 1 only: empty
    static = grid.refined(lambda points, times: field.density(points), step_size, 1e-4)  # a static field's
    assert static.occupied.shape == (1, 40, 40, 40) and bool(static.occupied.any())


@pytest.mark.parametrize("kernel", [True, False])
@pytest.mark.parametrize("time", [0.0, 0.25])
def test_an_image_renderer_marches_a_subset_of_the_samples_and_renders_the_same_image(kernel, time):
    """``for_image`` renders through the grid refined for the image's time: fewer samples, all of them samples
    of the plain march (the same steps from the same box), and the same image where the dropped samples are
    empty (the blobs' density is zero there), but for what lies behind an opaque surface: a kernel round stops a
    ray after the round in which its transmittance falls below ``early_stop``, and with fewer samples a round
    that is at another sample, so the opacity behind it differs by less than ``early_stop`` (the depth by as much
    of its value). The renderer itself keeps its trained grid."""
    if kernel and not fused.available():
        pytest.skip("the compiled kernels are not built here (no C++ compiler)")
    field = Blobs()
    grid = OccupancyGrid(AABB, resolution=20)
    renderer = OccupancyRenderer(field, grid, steps_per_cell=2.0)
    renderer.use_kernel = kernel
    grid = renderer.grid = _union_grid(field, renderer.step_size)
    rays = _one_time(_random_rays(1500, seed=7, times=False), time)
    background = torch.ones(3)
    with torch.no_grad():
        plain_samples, plain = renderer.march(rays, False), renderer(rays, randomized=False, background=background)
        for_image = renderer.for_image(time)
        image = for_image(rays, randomized=False, background=background)
        samples = renderer.march(rays, False, grid=for_image.keywords["grid"])
    assert renderer.grid is grid and for_image.keywords["grid"].resolution == 40
    plain_pairs = set(zip(plain_samples[0].tolist(), plain_samples[1].tolist()))
    pairs = set(zip(samples[0].tolist(), samples[1].tolist()))
    assert pairs < plain_pairs and len(pairs) < 0.8 * len(plain_pairs)  # a strict subset, and a smaller one
    assert float(plain.opacity.max()) > 0.9  # the blobs are in the image
    for name in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(getattr(image, name), getattr(plain, name), atol=renderer.early_stop,
                                   rtol=renderer.early_stop)
    assert float(image.marched_per_ray.mean()) < float(plain.marched_per_ray.mean())
    assert renderer.for_image(None) is renderer  # a static render keeps the trained grid
    renderer.refine_images = False
    assert renderer.for_image(time) is renderer


@pytest.mark.parametrize("size, factor", [(24, 4), (20, 3), (7, 8)])
def test_dilation_and_blocks_are_max_pooling_of_the_grid(size, factor):
    """The bool filters of the occupancy grid against ``max_pool3d`` on floats (the slow, plain reference)."""
    from models.occupancy import any_in_blocks, dilated

    occupied = torch.rand(2, size, size, size, generator=torch.Generator().manual_seed(size)) > 0.97
    pooled = torch.nn.functional.max_pool3d(occupied.float(), 3, stride=1, padding=1) > 0
    assert torch.equal(dilated(occupied), pooled)
    blocks = torch.nn.functional.max_pool3d(occupied.float(), factor, stride=factor, ceil_mode=True) > 0
    assert torch.equal(any_in_blocks(occupied, factor), blocks)


def test_a_render_gives_the_depth_where_each_pixels_opacity_reaches_one_half():
    """A semi-transparent ball (sigma 5): a pixel's opacity reaches 1/2 ln 2 / sigma into the ball along its ray,
    where its ray has that much length inside; rays with less stay below 1/2 and get no median depth."""
    cameras = _camera(size=12)
    rays = image_rays(cameras, 0, near=2.0, far=6.0)
    ball = Ball(radius=1.0, sigma=5.0)
    grid = OccupancyGrid(AABB, resolution=32, dilate=True)
    renderer = OccupancyRenderer(ball, grid, steps_per_cell=8.0)
    grid.update(lambda p, t: ball.density(p), renderer.step_size, fraction=1.0)
    assert render_chunked(renderer, rays, 4096).median_depth is None  # only where asked for (export)
    renderer.render_median_depth = True
    out = render_chunked(renderer, rays, 4096)
    assert out.median_depth is not None and out.median_depth.shape == out.depth.shape
    flat = rays.reshape(-1)
    speed = flat.directions.norm(dim=-1)  # world length per unit of z-depth
    along = -(flat.origins * flat.directions).sum(-1) / speed ** 2  # ray parameter nearest the centre
    miss = flat.origins.norm(dim=-1) ** 2 - along ** 2 * speed ** 2  # squared distance of that point
    half_chord = torch.sqrt((1.0 - miss).clamp(min=0)) / speed
    enters, inside = along - half_chord, 2 * half_chord * speed  # world length inside the ball
    crossing = enters + math.log(2.0) / (ball.sigma * speed)
    median = out.median_depth.reshape(-1)
    reaches = inside * ball.sigma > math.log(2.0) + 0.1  # clear of the rim, where the steps' edges matter
    assert int(reaches.sum()) > 20
    assert float((median[reaches] - crossing[reaches]).abs().max()) < renderer.step_size
    assert bool((median[inside * ball.sigma < math.log(2.0) - 0.1] == 0).all())
    # the expected depth of a semi-transparent ball lies deeper than its median: it averages the whole chord
    expected = (out.depth / out.opacity.clamp(min=1e-6)).reshape(-1)
    assert bool((expected[reaches] > median[reaches]).all())
