"""The project's compiled CPU kernels, PyTorch ops in ``torch.ops.vidnerf``:

- ``csrc/plane_product.cpp``, the fused plane features: K planes sampled bilinearly at N points and multiplied,
  forward and backward in one pass each (below);
- ``csrc/march.cpp``, the occupancy grid march of :class:`models.occupancy_renderer.OccupancyRenderer` (:func:`march`);
- ``csrc/field_mlp.cpp``, the fast field's passes without gradients: the planes straight into the density MLP
  (:func:`plane_mlp`) and a small ReLU MLP alone (:func:`mlp`).

Why: a late ``fastdyn`` step spent more than half its field time in ``grid_sample``'s backward pass, the products
between planes and their autograd bookkeeping (one zero-filled full-size gradient per selected plane). The
kernel computes the same numbers (``grid_sample`` bilinear, border, align_corners=True, then the product) and
their gradient with respect to the planes; the points' coordinates get none, so it is used only where they do
not need one.

It is compiled on first use with the system's C++ compiler against the installed torch (about a minute, once
per machine and torch version; cached under ``$XDG_CACHE_HOME/vidnerf``, default ``~/.cache/vidnerf``). Where
it cannot be built (no compiler, no headers) or ``VIDNERF_FUSED=0`` is set, :func:`available` is False and the
callers keep the ``grid_sample`` path, which gives the same numbers on every device.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import subprocess
import sys
import tempfile
import threading
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

from models.hardware import cpu_fields

SOURCES = tuple(Path(__file__).parent / "csrc" / name for name in ("plane_product.cpp", "march.cpp", "field_mlp.cpp"))
HEADERS = tuple(Path(__file__).parent / "csrc" / name for name in ("planes.h",))


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "vidnerf"


def cpu_signature() -> str:
    """What ``-march=native`` compiles for: the CPU's model name and instruction-set flags (elsewhere the
    platform's processor string). Part of the cache key, so a home folder shared by machines with different CPUs
    never loads a kernel built for another one."""
    import platform

    fields = cpu_fields()
    if not fields:
        return f"{platform.machine()} {platform.processor()}"
    return f"{platform.machine()} " + " | ".join(f"{k}: {v}" for k, v in sorted(fields.items()))


def library_path() -> Path:
    """Where the compiled kernels for these sources, compiler command (torch's paths and ABI), Python and CPU
    live."""
    compiles, link = compile_commands(Path("out"), Path("work"))
    commands = " ".join(" ".join(command) for command in (*compiles, link))
    recipe = (b"".join(source.read_bytes() for source in (*SOURCES, *HEADERS)) + commands.encode() + sys.version.encode()
              + cpu_signature().encode())
    key = hashlib.sha256(recipe).hexdigest()[:16]
    return cache_dir() / f"kernels_{key}.so"


def compile_commands(output: Path, work: Path) -> tuple[list[list[str]], list[str]]:
    """The commands that build the library ``output``: one per source, each compiling it to an object file in
    ``work`` (run side by side), then the one that links them."""
    from torch.utils import cpp_extension

    compiler = os.environ.get("CXX", "g++")
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    includes = [f"-I{path}" for path in cpp_extension.include_paths()]
    libraries = [f"-L{path}" for path in cpp_extension.library_paths()]
    rpaths = [f"-Wl,-rpath,{path}" for path in cpp_extension.library_paths()]
    # -march=native: built for the CPU it runs on (the cache key holds that CPU's flags, see cpu_signature);
    # -ffp-contract=off: no multiply-add fused into one rounding, so the march's float32 arithmetic is the tensor
    # code's to the bit
    flags = ["-O3", "-march=native", "-ffp-contract=off", "-std=c++17", "-fPIC", "-fopenmp",
             f"-D_GLIBCXX_USE_CXX11_ABI={abi}"]
    objects = [work / f"{source.stem}.o" for source in SOURCES]
    compiles = [[compiler, *flags, *includes, "-c", str(source), "-o", str(obj)] for source, obj in zip(SOURCES, objects)]
    link = [compiler, "-shared", "-fopenmp", *map(str, objects), "-o", str(output), *libraries, *rpaths,
            "-lc10", "-ltorch_cpu", "-ltorch"]
    return compiles, link


def build(path: Path) -> None:
    """Compile the kernels to ``path``, the sources side by side (through a temporary folder and file in the
    same folder, then renamed: a concurrent or interrupted build never leaves a half-written library). Raises
    ``RuntimeError`` with the compiler's message."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(handle)
    try:
        with tempfile.TemporaryDirectory(dir=path.parent) as work:
            compiles, link = compile_commands(Path(temporary), Path(work))
            running = [subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                       for command in compiles]
            errors = [process.communicate()[1] for process in running]
            failed = [error for process, error in zip(running, errors) if process.returncode != 0]
            if not failed:
                done = subprocess.run(link, capture_output=True, text=True)
                failed = [done.stderr] if done.returncode != 0 else []
            if failed:
                names = ", ".join(source.name for source in SOURCES)
                raise RuntimeError(f"compiling {names} failed: {failed[0].strip()[-2000:]}")
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)


@lru_cache(maxsize=1)
def available() -> bool:
    """Whether the fused kernel is loaded (built first if needed); False when ``VIDNERF_FUSED=0`` or it
    cannot be built here (the callers then use ``grid_sample``)."""
    if os.environ.get("VIDNERF_FUSED", "1") == "0":
        return False
    path = library_path()
    try:
        if not path.exists():
            build(path)
        torch.ops.load_library(str(path))
    except (OSError, RuntimeError, subprocess.SubprocessError):
        return False
    return hasattr(torch.ops.vidnerf, "plane_product")


def kernel_name() -> str:
    """Which path samples the planes here, as runs and benchmark records name it: "fused" or "grid_sample"."""
    return "fused" if available() else "grid_sample"


_SCOPE = threading.local()  # .copies: {id(level): its channel-last copy} inside same_planes(), else unset


@contextlib.contextmanager
def same_planes():
    """A block in which the planes do not change (one renderer forward: its marching segments and its colour
    pass, before any optimizer step): the kernel reads each level through one channel-last copy made at its first
    use, instead of the copy it makes at every call (34 MB for the five levels of ``fast``; a 400x400 render
    called it about 600 times, a third of its time). Per thread, so a viewer rendering beside a training loop
    keeps its own; nested blocks share the outer one's copies."""
    if getattr(_SCOPE, "copies", None) is not None:
        yield
        return
    _SCOPE.copies = {}
    try:
        yield
    finally:
        _SCOPE.copies = None


def channel_last(level: Tensor) -> Tensor:
    """``level [P, C, H, W]`` as the kernel reads it (channel-last): inside :func:`same_planes` one copy per level
    for the block; outside it the level itself (the kernel then copies it)."""
    return _scoped(level, lambda: level.detach().contiguous(memory_format=torch.channels_last), level)


def _scoped(owner, make, outside):
    """Inside :func:`same_planes`, ``make()`` made once per block for ``owner`` (a parameter or module, which
    outlives the block, so its id is not reused inside it); outside it ``outside``."""
    copies = getattr(_SCOPE, "copies", None)
    if copies is None:
        return outside
    key = id(owner)
    if key not in copies:
        copies[key] = (owner, make())
    return copies[key][1]


class _PlaneProduct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, coords: Tensor, *levels: Tensor) -> Tensor:
        stored = [channel_last(level) for level in levels]
        ctx.save_for_backward(coords, *stored)
        return torch.ops.vidnerf.plane_product(stored, coords)

    @staticmethod
    def backward(ctx, grad: Tensor):
        coords, *levels = ctx.saved_tensors
        grads = torch.ops.vidnerf.plane_product_backward(grad.contiguous(), levels, coords)
        return (None, *grads)


class _KnownPlaneProduct(torch.autograd.Function):
    """``known``, the plane product computed before at ``coords`` from the planes unchanged, with the gradient
    with respect to the planes that :class:`_PlaneProduct` gives (its backward needs only the coordinates)."""

    @staticmethod
    def forward(ctx, known: Tensor, coords: Tensor, sizes: tuple[int, ...], *levels: Tensor) -> Tensor:
        ctx.sizes = sizes
        ctx.save_for_backward(coords, *[channel_last(level) for level in levels])
        return known.view_as(known)

    @staticmethod
    def backward(ctx, grad: Tensor):
        coords, *levels = ctx.saved_tensors
        grads, start, column = [], 0, 0
        for size in ctx.sizes:  # plane sets per level; each level's channels are a block of the columns
            sets = levels[start:start + size]
            channels = sets[0].shape[1]
            part = grad[:, column:column + channels].contiguous()
            grads.extend(torch.ops.vidnerf.plane_product_backward(part, sets, coords))
            start, column = start + size, column + channels
        return (None, None, None, *grads)


def known_plane_product(levels: list[list[Tensor]], coords: Tensor, known: Tensor) -> Tensor:
    """``known [N, sum C_l]``, what ``torch.cat([plane_product(sets, coords) for sets in levels], -1)`` gave
    before, with the planes unchanged since (a pass without gradients): returned as it is, differentiable with
    respect to the levels as that expression is, without looking the planes up again."""
    if not available():
        raise RuntimeError("the fused plane kernel is not available here (VIDNERF_FUSED=0 or no C++ compiler); "
                           "use models.planes' grid_sample path")
    flat = [level for sets in levels for level in sets]
    return _KnownPlaneProduct.apply(known, coords.contiguous(), tuple(len(sets) for sets in levels), *flat)


def usable(levels: list[Tensor], coords: Tensor) -> bool:
    """Whether :func:`plane_product` can serve these inputs: float32 on the CPU, coordinates without gradients,
    and the kernel built."""
    tensors = [coords, *levels]
    return (all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors) and not coords.requires_grad
            and available())


def plane_product(levels: list[Tensor], coords: Tensor) -> Tensor:
    """Bilinear features (grid_sample's border, align_corners=True) of every plane of ``levels`` (each
    ``[P_i, C, H_i, W_i]``, the same C) at ``coords [sum P_i, N, 2]`` (u along W, v along H, in [-1, 1]),
    multiplied across all the planes: ``[N, C]``; differentiable with respect to the levels."""
    if not available():
        raise RuntimeError("the fused plane kernel is not available here (VIDNERF_FUSED=0 or no C++ compiler); "
                           "use models.planes' grid_sample path")
    return _PlaneProduct.apply(coords.contiguous(), *levels)


def flush_denormals() -> int:
    """Flush denormal floats to zero on this process's CPU threads, for the rest of the process; returns how many
    of torch's threads were set (0 where the kernel is not built: then only this thread and any pool thread
    started after this call are).

    Why: products of small plane features, and Adam's second moments, reach denormals (below 1.2e-38) in a
    trained field, and each costs about a hundred times a normal operation on x86: a late jumpingjacks step took
    225 ms with them and 155 ms without (bench/step_profile.py). Values that small change nothing a render can
    show."""
    torch.set_flush_denormal(True)
    return int(torch.ops.vidnerf.flush_denormals(True)) if available() else 0


def march_usable(like: Tensor) -> bool:
    """Whether :func:`march` can march rays stored like ``like`` (float32 on the CPU, the kernels built)."""
    return like.device.type == "cpu" and like.dtype == torch.float32 and available()


def march(origins: Tensor, directions: Tensor, t_enter: Tensor, t_exit: Tensor, dt: Tensor, offset: Tensor,
          rays: Tensor, first_step: Tensor, bins: Tensor, occupied: Tensor, aabb: Tensor, total_steps: int,
          budget: int, coarse: Tensor | None = None, skip_factor: int = 0, skip_block: int = 1,
          density: Tensor | None = None, depth: Tensor | None = None, stop_depth: float = 0.0,
          step_size: float = 0.0, slack: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """March rays ``rays [A]`` (indices into the per-ray ``origins [R, 3]``, ``directions [R, 3]``, ``t_enter``,
    ``t_exit``, ``dt``, ``offset [R]``) from their steps ``first_step [A]``: step ``s`` is at ``t = t_enter + (s +
    offset) * dt``, while ``s < total_steps`` and ``t < t_exit``. Each ray keeps at most ``budget`` samples whose
    point lies in an occupied cell of ``occupied [T, G, G, G]`` (bool, time bin ``bins [A]``) over the box ``aabb
    [2, 3]``. With ``skip_factor`` > 0, a block of ``skip_block`` steps whose middle is in an empty block of
    ``coarse [T, B, B, B]`` (``OccupancyGrid.coarse_occupied(skip_factor)``) is passed over whole. Returns the
    packed samples, ray by ray and in order along each: their rays ``[M]``, ``t [M]`` and points ``[M, 3]``, then
    per marching ray the step to go on from ``[A]`` and whether it is done ``[A]``.

    With ``density [T, G, G, G]`` (the grid's per-cell densities, float32) and ``depth [A]`` (each ray's optical
    depth so far), a ray's round also ends ``slack`` kept samples after the one where ``depth`` plus its kept
    samples' cell densities times ``step_size`` reach ``stop_depth``: the round's samples are a prefix of those
    without it, and the ray is not done (a prediction that came too soon costs it one more round)."""
    if coarse is None or skip_factor == 0:
        coarse, skip_factor = occupied, 0
    return torch.ops.vidnerf.march_occupied(origins, directions, t_enter, t_exit, dt, offset, rays, first_step, bins,
                                            occupied, aabb, int(total_steps), int(budget), coarse, int(skip_factor),
                                            int(skip_block), density, depth, float(stop_depth), float(step_size),
                                            int(slack))


def mlp_usable(mlp, x: Tensor) -> bool:
    """Whether :func:`mlp` and :func:`plane_mlp` can run ``mlp`` (a :class:`models.mlp.MLP`) on ``x``: no
    gradients wanted, float32 on the CPU, no skip connections, every width at most 256, the kernels built."""
    widths = [mlp.in_dim, mlp.out_dim, *(layer.out_features for layer in mlp.hidden)]
    return (not torch.is_grad_enabled() and x.device.type == "cpu" and x.dtype == torch.float32 and not mlp.skips
            and max(map(_eights, widths)) <= 256 and mlp.output.weight.dtype == torch.float32 and available())


def _eights(width: int) -> int:
    """``width`` rounded up to a multiple of 8 (the kernels' vectors)."""
    return -(-width // 8) * 8


def _padded(value: Tensor, rows: int, columns: int) -> Tensor:
    out = value.new_zeros(rows, columns)
    out[:value.shape[0], :value.shape[1]] = value
    return out


def mlp_layers(mlp) -> tuple[list[Tensor], list[Tensor]]:
    """``mlp``'s layers as the kernels read them: each weight transposed to ``[in, out]``, ``out`` padded with
    zeros to a multiple of 8 (and the next layer's ``in`` with it), each bias padded as its ``out``. The padded
    units are 0 after the ReLU and meet zero weights, so the outputs are the MLP's (the last ``out - out_dim``
    columns 0). Inside :func:`same_planes`, made once per block."""
    def make() -> tuple[list[Tensor], list[Tensor]]:
        weights, biases, rows = [], [], mlp.in_dim
        for linear in (*mlp.hidden, mlp.output):
            columns = _eights(linear.out_features)
            weights.append(_padded(linear.weight.detach().T, rows, columns))
            biases.append(_padded(linear.bias.detach()[None], 1, columns)[0])
            rows = columns
        return weights, biases

    layers = _scoped(mlp, make, None)
    return make() if layers is None else layers


def mlp(module, x: Tensor) -> Tensor:
    """``module(x)`` (a :class:`models.mlp.MLP`, :func:`mlp_usable`) for ``x [N, in]``, without gradients: ``[N,
    out]``, the same numbers to float rounding."""
    weights, biases = mlp_layers(module)
    return torch.ops.vidnerf.mlp(x, weights, biases)[:, :module.out_dim]


def plane_mlp(levels: list[list[Tensor]], coords: Tensor, module, scale: Tensor | None = None,
              return_features: bool = False) -> tuple[Tensor, Tensor | None]:
    """``module(features * scale)`` for the plane features ``features = sample_plane_product(levels, coords)``
    (:func:`models.planes.sample_plane_product`'s arguments; :func:`usable` and :func:`mlp_usable`), in one pass
    over the points without gradients: ``[N, out]``, and with ``return_features`` those features ``[N, E]`` (the
    plane kernel's numbers to the bit), else None."""
    flat = [channel_last(level) for sets in levels for level in sets]
    weights, biases = mlp_layers(module)
    out, features = torch.ops.vidnerf.plane_mlp(flat, [len(sets) for sets in levels], coords, scale, weights,
                                                biases, return_features)
    return out[:, :module.out_dim], features if return_features else None
