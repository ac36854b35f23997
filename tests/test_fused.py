"""The fused CPU plane kernel (models/fused.py) against the grid_sample path it replaces (which
tests/test_planes.py checks against a by-hand bilinear lookup): the same features and the same gradients."""

from __future__ import annotations

import pytest
import torch

from models import fused
from models.fast import FastField, FastFieldConfig
from models.planes import TriPlaneEncoding, grid_sample_product, sample_plane_product

needs_kernel = pytest.mark.skipif(not fused.available(), reason="the fused kernel cannot be built here (no C++ "
                                  "compiler or VIDNERF_FUSED=0); the grid_sample path is used instead")


def reference(levels: list[list[torch.Tensor]], coords: torch.Tensor) -> torch.Tensor:
    features = []
    for sets in levels:
        product, start = 1.0, 0
        for planes in sets:
            product = product * grid_sample_product(planes, coords[start:start + planes.shape[0]])
            start += planes.shape[0]
        features.append(product)
    return torch.cat(features, dim=-1)


def random_levels(channels: int, generator: torch.Generator) -> list[list[torch.Tensor]]:
    """Two levels of a space set [3, C, R, R] and a time set [3, C, T, R'] (R' != R: capped time planes; T per
    level)."""
    shapes = [((3, channels, 5, 5), (3, channels, 4, 3)), ((3, channels, 9, 9), (3, channels, 6, 9))]
    return [[(torch.rand(*shape, generator=generator) + 0.5).requires_grad_() for shape in pair] for pair in shapes]


@needs_kernel
@pytest.mark.parametrize("channels", [3, 8, 16, 32, 48])
def test_fused_product_and_gradients_equal_grid_sample(channels):
    generator = torch.Generator().manual_seed(channels)
    levels = random_levels(channels, generator)
    coords = torch.rand(6, 5000, 2, generator=generator) * 2.4 - 1.2  # some outside [-1, 1]: the border
    coords[:, :4] = torch.tensor([-1.0, 1.0])  # exact corners
    weights = torch.randn(5000, 2 * channels, generator=generator)
    grads = []
    for fn in (reference, sample_plane_product):
        for planes in (p for sets in levels for p in sets):
            planes.grad = None
        out = fn(levels, coords)
        (out * weights).sum().backward()
        grads.append((out.detach(), [p.grad.clone() for sets in levels for p in sets]))
    (want, want_grads), (got, got_grads) = grads
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    for g, w in zip(got_grads, want_grads):
        assert torch.allclose(g, w, rtol=1e-4, atol=1e-4 * float(w.abs().max()))


@needs_kernel
def test_fast_field_is_the_same_with_and_without_the_kernel(monkeypatch):
    torch.manual_seed(0)
    field = FastField(FastFieldConfig(resolutions=(8, 16), channels=8, hidden=16, time_resolution=(3, 5)),
                      torch.tensor([[-1.0] * 3, [1.0] * 3]))
    with torch.no_grad():
        for planes in field.time_planes.planes:
            planes.add_(0.2 * torch.randn_like(planes))
    x, d, t = torch.rand(300, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(300, 3), dim=-1), torch.rand(300)
    results = []
    for use_kernel in (True, False):
        monkeypatch.setattr(fused, "usable", lambda levels, coords, on=use_kernel: on)
        field.zero_grad()
        out = field(x, d, t)
        (out.rgb.sum() + out.density.sum()).backward()
        results.append((out.rgb.detach(), out.density.detach(), [p.grad.clone() for p in field.parameters()]))
    (rgb, density, grads), (rgb_ref, density_ref, grads_ref) = results
    assert torch.allclose(rgb, rgb_ref, atol=1e-6) and torch.allclose(density, density_ref, rtol=1e-5)
    for g, w in zip(grads, grads_ref):
        assert torch.allclose(g, w, rtol=1e-4, atol=1e-5 * (1 + float(w.abs().max())))


def test_coordinates_with_gradients_take_the_grid_sample_path():
    levels = [[torch.rand(3, 4, 5, 5, requires_grad=True)]]
    coords = (torch.rand(3, 10, 2) * 2 - 1).requires_grad_()  # e.g. deformed positions (fastdef)
    assert not fused.usable([levels[0][0]], coords)
    sample_plane_product(levels, coords).sum().backward()
    assert coords.grad is not None and coords.grad.abs().sum() > 0


@needs_kernel
def test_flush_denormals_sets_every_thread_and_zeroes_denormals():
    assert fused.flush_denormals() == torch.get_num_threads()
    tiny = torch.full((4,), 1e-39)  # below float32's smallest normal, 1.2e-38
    assert torch.all(tiny * 1.0 == 0)


def test_unbuildable_kernel_means_not_available(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    fused.available.cache_clear()
    try:
        assert not fused.available()
        assert not list((tmp_path / "vidnerf").glob("*.so*"))  # nothing half-written left behind
        with pytest.raises(RuntimeError, match="not available"):
            fused.plane_product([torch.rand(3, 4, 5, 5)], torch.zeros(3, 2, 2))
    finally:
        monkeypatch.undo()
        fused.available.cache_clear()


def test_the_kernel_can_be_switched_off(monkeypatch):
    monkeypatch.setenv("VIDNERF_FUSED", "0")
    fused.available.cache_clear()
    try:
        assert not fused.available()
        assert not fused.usable([torch.rand(3, 4, 5, 5)], torch.zeros(3, 2, 2))
    finally:
        monkeypatch.undo()
        fused.available.cache_clear()


def test_the_kernel_cache_key_changes_with_the_cpu(monkeypatch):
    """A home folder shared by two machines: a kernel built with -march=native for one CPU is never loaded on
    another (the key holds the CPU's model and flags)."""
    here = fused.library_path()
    monkeypatch.setattr(fused, "cpu_signature", lambda: "x86_64 flags: avx2 fma | model name: another CPU")
    assert fused.library_path() != here and fused.library_path().parent == here.parent


@needs_kernel
def test_inside_same_planes_each_level_is_copied_once_and_outside_never_kept():
    """Inside ``same_planes`` (one renderer forward) the kernel reads each level through one channel-last copy;
    the block's end drops it, so a plane changed in place afterwards (a fused optimizer step, which does not bump
    a tensor's version) is read afresh; gradients still reach the parameter."""
    generator = torch.Generator().manual_seed(7)
    level = torch.nn.Parameter(torch.rand(3, 8, 6, 6, generator=generator) + 0.5)
    coords = torch.rand(3, 400, 2, generator=generator) * 2 - 1
    assert fused.channel_last(level) is level  # no block: nothing kept
    with fused.same_planes():
        first = fused.channel_last(level)
        assert fused.channel_last(level) is first and first.is_contiguous(memory_format=torch.channels_last)
        with fused.same_planes():  # nested: the same copies
            assert fused.channel_last(level) is first
        inside = fused.plane_product([level], coords)
        inside.sum().backward()
    assert level.grad is not None and float(level.grad.abs().sum()) > 0
    torch.testing.assert_close(inside.detach(), grid_sample_product(level.detach(), coords), atol=1e-5, rtol=1e-5)
    optimizer = torch.optim.Adam([level], lr=0.1, fused=True)
    optimizer.step()
    with fused.same_planes(), torch.no_grad():
        after = fused.plane_product([level], coords)
    torch.testing.assert_close(after, grid_sample_product(level.detach(), coords), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(after, inside.detach())  # the step changed the planes, and the copy followed


@needs_kernel
def test_planes_are_stored_channel_last_and_stay_so_through_a_training_step():
    """The fast field's plane levels are parameters in the layout the kernel reads (models.planes.plane_parameter):
    no copy is made for them inside a renderer forward, the kernel's gradient comes in that layout, and a fused
    Adam step keeps it; the values are those of the plain layout (same init, same features)."""
    torch.manual_seed(0)
    field = FastField(FastFieldConfig(resolutions=(8, 16), channels=8, hidden=16, time_resolution=4),
                      torch.tensor([[-1.0] * 3, [1.0] * 3]))
    levels = [p for p in field.parameters() if p.dim() == 4]
    assert levels and all(p.is_contiguous(memory_format=torch.channels_last) for p in levels)
    torch.manual_seed(1)
    encoding = TriPlaneEncoding(resolutions=(4, 8), channels=8, init_range=(0.1, 0.5))
    torch.manual_seed(1)
    plain = [torch.empty(3, 8, r, r).uniform_(0.1, 0.5) for r in (4, 8)]
    assert all(torch.equal(a, b.detach()) for a, b in zip(plain, encoding.planes))  # the layout leaves the values
    with fused.same_planes():
        assert all(fused.channel_last(p).data_ptr() == p.data_ptr() for p in levels)  # read in place
    x, d, t = torch.rand(300, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(300, 3), dim=-1), torch.rand(300)
    out = field(x, d, t)
    (out.rgb.sum() + out.density.sum()).backward()
    assert all(p.grad is not None and p.grad.stride() == p.stride() for p in levels)
    optimizer = torch.optim.Adam(field.parameters(), lr=0.01, fused=True)
    optimizer.step()
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in levels)
    assert all(optimizer.state[p]["exp_avg_sq"].stride() == p.stride() for p in levels)


def _mlp(in_dim: int, out_dim: int, width: int, depth: int, seed: int):
    from models.mlp import MLP

    torch.manual_seed(seed)
    return MLP(in_dim, out_dim, width, depth)


@needs_kernel
@pytest.mark.parametrize("in_dim, out_dim, width, depth", [(40, 16, 64, 1), (30, 3, 64, 2), (7, 5, 20, 3),
                                                           (48, 16, 128, 1)])
def test_the_compiled_mlp_gives_the_mlps_outputs(in_dim, out_dim, width, depth):
    """``fused.mlp``: the module's outputs, for widths that are and are not multiples of 8 (zero-padded in
    the kernel), to float rounding; and the padded layers it reads hold the module's weights and zeros."""
    module = _mlp(in_dim, out_dim, width, depth, seed=in_dim)
    x = torch.randn(1000, in_dim)
    with torch.no_grad():
        assert fused.mlp_usable(module, x)
        want, got = module(x), fused.mlp(module, x)
        weights, biases = fused.mlp_layers(module)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    first = weights[0]
    assert first.shape == (in_dim, -(-width // 8) * 8)
    assert torch.equal(first[:, :width], module.hidden[0].weight.T) and not first[:, width:].any()
    assert not biases[-1][out_dim:].any()


@needs_kernel
def test_the_compiled_mlp_is_not_used_with_gradients_or_skips():
    module = _mlp(8, 4, 16, 2, seed=0)
    x = torch.randn(10, 8)
    assert not fused.mlp_usable(module, x)  # gradients are on
    with torch.no_grad():
        assert fused.mlp_usable(module, x) and not fused.mlp_usable(module, x.double())
        from models.mlp import MLP

        assert not fused.mlp_usable(MLP(8, 4, 16, 3, skips=(1,)), x)
        assert not fused.mlp_usable(_mlp(8, 4, 300, 1, seed=0), x)  # wider than the kernel holds


@needs_kernel
@pytest.mark.parametrize("channels", [3, 8, 16, 32, 48])
@pytest.mark.parametrize("scaled", [False, True])
def test_the_planes_straight_into_the_mlp_give_the_features_and_outputs_of_the_two_steps(channels, scaled):
    """``fused.plane_mlp``: the plane features of ``sample_plane_product`` to the bit (a training step's density
    pass hands them on) and the MLP of the (scaled) features to float rounding, for space and space-time sets."""
    generator = torch.Generator().manual_seed(10 + channels)
    levels = [[p.detach() for p in sets] for sets in random_levels(channels, generator)]
    coords = torch.rand(6, 3000, 2, generator=generator) * 2.4 - 1.2
    module = _mlp(2 * channels, 16, 64, 1, seed=channels)
    scale = torch.rand(2 * channels, generator=generator) if scaled else None
    with torch.no_grad():
        features = sample_plane_product(levels, coords)
        want = module(features if scale is None else features * scale)
        got, got_features = fused.plane_mlp(levels, coords, module, scale, return_features=True)
        alone, none = fused.plane_mlp(levels, coords, module, scale)
    assert torch.equal(got_features, features) and none is None and torch.equal(alone, got)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@needs_kernel
@pytest.mark.parametrize("dynamic", [False, True])
def test_a_fast_fields_passes_without_gradients_run_compiled_and_give_the_same_numbers(dynamic, monkeypatch):
    """Without gradients a fast field's density, geometry, plane features and colour come from the compiled
    passes, as the plain torch ones give them (the level ramp's weights too)."""
    torch.manual_seed(1)
    field = FastField(FastFieldConfig(resolutions=(8, 16, 32), channels=8, time_resolution=5 if dynamic else None,
                                      level_ramp=0.5), torch.tensor([[-1.0] * 3, [1.0] * 3]))
    field.before_step(0.3)  # the finest level half on
    assert field.ramping
    with torch.no_grad():
        for p in field.parameters():
            p.add_(0.1 * torch.randn_like(p))
    x, d = torch.rand(500, 3) * 2.2 - 1.1, torch.nn.functional.normalize(torch.randn(500, 3), dim=-1)
    t = torch.rand(500, 1) if dynamic else None
    calls = []
    real = fused.plane_mlp
    monkeypatch.setattr(fused, "plane_mlp", lambda *a, **k: calls.append(1) or real(*a, **k))
    results = []
    for compiled in (True, False):
        monkeypatch.setattr(fused, "mlp_usable", lambda module, like, on=compiled: on and not torch.is_grad_enabled())
        with torch.no_grad():
            density, geometry = field.density_and_geometry(x, t)
            _, encoding = field.density_and_encoding(x, t)
            out = field.from_geometry(density, geometry, d)
        results.append((density, geometry, encoding, out.rgb))
    assert len(calls) == 2  # the compiled run's two density passes, none in the plain one
    for got, want in zip(*results):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert torch.equal(results[0][2], results[1][2])  # the plane features to the bit
