"""Training on several processes at once (``torchrun``): what the processes share and when.

Vocabulary: a *rank* is one training process, numbered from 0; the *world* is how many there are in all, the
*local world* how many run on this machine (torchrun's ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``LOCAL_WORLD_SIZE``). Rank 0 is the *main* rank: it alone owns the run folder. A :class:`Group` describes this
process's place; with ``WORLD_SIZE`` unset or 1 it is :data:`SINGLE`, and every function here returns at once,
touching nothing (no process group, no RNG, no tensor), so a one-process run is exactly what it was.

Every collective has a time limit, ``VIDNERF_DIST_TIMEOUT`` seconds (default 300): a rank that died or hangs
gives the others a :class:`RunError` naming the collective, not a hang. CPU tensors travel through gloo and CUDA
tensors through NCCL (the backend ``cpu:gloo,cuda:nccl`` where CUDA is present, else ``gloo``).
"""

from __future__ import annotations

import atexit
import contextlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import Tensor

from geometry.errors import InputError, RunError
from models.occupancy import OccupancyGrid

TIMEOUT_VARIABLE = "VIDNERF_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 300.0
# The seeds of step s's random draws: seed + stream * STREAM_STRIDE + s * STEP_STRIDE (mod 2^63). Large odd
# constants (the golden ratio's and splitmix64's) so nearby seeds, streams and steps never give the same stream.
STREAM_STRIDE = 0x9E3779B97F4A7C15
STEP_STRIDE = 0xBF58476D1CE4E5B9


@dataclass(frozen=True)
class Group:
    """This process's place among the training processes (see the module docstring)."""
    rank: int = 0
    world: int = 1
    local_world: int = 1
    backend: str | None = None  # None: one process, no process group
    timeout_s: float = DEFAULT_TIMEOUT_S

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE = Group()


def timeout_seconds(environ=os.environ) -> float:
    """``VIDNERF_DIST_TIMEOUT`` as seconds (default 300); InputError for a value that is not a positive number."""
    text = environ.get(TIMEOUT_VARIABLE)
    if text is None:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise InputError(f"{TIMEOUT_VARIABLE} must be a positive number of seconds, got {text!r}")
    return value


def threads_per_rank(cpus: int | None, local_world: int) -> int:
    """CPU threads for each of ``local_world`` ranks sharing ``cpus`` cores, so they do not oversubscribe them."""
    return max(1, (cpus or 1) // max(1, local_world))


def init_from_environment() -> Group:
    """The process group torchrun's environment (``os.environ``, read by ``env://``) describes, initialised (or
    the one already initialised); :data:`SINGLE`, touching nothing, when ``WORLD_SIZE`` is unset or 1. Sets this
    rank's CPU threads and, where CUDA is present, its GPU (``LOCAL_RANK``)."""
    environ = os.environ
    world = int(environ.get("WORLD_SIZE", "1") or "1")
    if world <= 1:
        return SINGLE
    missing = [name for name in ("RANK", "MASTER_ADDR", "MASTER_PORT") if name not in environ]
    if missing:
        raise InputError(f"WORLD_SIZE is {world} but {', '.join(missing)} is not set: start the processes with "
                         f"torchrun (or vidnerf train --nproc N), which sets them")
    rank, timeout = int(environ["RANK"]), timeout_seconds(environ)
    local_rank = int(environ.get("LOCAL_RANK", "0"))
    local_world = int(environ.get("LOCAL_WORLD_SIZE", str(world)))
    cuda = torch.cuda.is_available()
    backend = "cpu:gloo,cuda:nccl" if cuda else "gloo"
    if cuda and local_rank < torch.cuda.device_count():
        torch.cuda.set_device(local_rank)
    torch.set_num_threads(threads_per_rank(os.cpu_count(), local_world))
    if not dist.is_initialized():
        try:
            dist.init_process_group(backend, rank=rank, world_size=world, timeout=timedelta(seconds=timeout))
            atexit.register(_destroy_at_exit)
        except (RuntimeError, ValueError) as error:  # DistStoreError, DistNetworkError: no rendezvous in time
            raise RunError(f"process {rank} of {world} could not reach the rendezvous at {environ['MASTER_ADDR']}:"
                           f"{environ['MASTER_PORT']} within {timeout:g} s ({_first_line(error)}); check that every "
                           f"process was started and the address is reachable, or raise {TIMEOUT_VARIABLE}") from None
    return Group(rank, world, local_world, backend, timeout)


@contextlib.contextmanager
def process_group():
    """:func:`init_from_environment` for a ``with`` block. The process group, once made, lives as long as the
    process (destroyed at its exit): a second group made after destroying the first, under the same torchrun
    store, reads the first one's stale addresses and hangs (seen with ``train`` then ``eval`` in one process)."""
    yield init_from_environment()


def _destroy_at_exit() -> None:
    if dist.is_available() and dist.is_initialized():
        with contextlib.suppress(RuntimeError, ValueError):
            dist.destroy_process_group()


def check_devices(device: torch.device, group: Group) -> None:
    """InputError when more ranks on this machine train on CUDA than it has GPUs (NCCL needs one GPU each)."""
    if group.active and device.type == "cuda" and group.local_world > torch.cuda.device_count():
        raise InputError(f"{group.local_world} processes on this machine but {torch.cuda.device_count()} GPU(s): "
                         f"NCCL needs one GPU per process; start at most that many, or train with --device cpu")


def split(total: int, world: int, name: str) -> int:
    """Each rank's share of the global ``total`` (a batch size); InputError when ``world`` does not divide it."""
    if total % world:
        lower, upper = total // world * world, (total // world + 1) * world
        options = f"{lower} or {upper}" if lower else f"{upper}"
        raise InputError(f"{name} {total} does not split evenly over {world} processes; use {options}, or a number "
                         f"of processes that divides it")
    return total // world


def batch_seed(seed: int, step: int, stream: int = 0) -> int:
    """The seed of training step ``step``'s draws (stream 0: its batch; 1: the rest, e.g. an occupancy grid's
    probes), the same in every process; ``seed`` itself for step 0's batch."""
    return (seed + stream * STREAM_STRIDE + step * STEP_STRIDE) % 2**63


def _first_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    return (lines[0] if lines else type(error).__name__)[:200]


@contextlib.contextmanager
def _collective(group: Group, what: str):
    """Turn a failed or timed-out collective into one RunError line that says which rank waited for what."""
    try:
        yield
    except (InputError, RunError):
        raise
    except RuntimeError as error:  # gloo: connection closed or timeout; NCCL: the watchdog's abort
        raise RunError(f"process {group.rank} of {group.world} lost the others during {what}: another process "
                       f"stopped or did not answer within {group.timeout_s:g} s ({_first_line(error)}); "
                       f"{TIMEOUT_VARIABLE} sets that limit") from None


def barrier(group: Group) -> None:
    """Wait until every rank gets here (within the time limit)."""
    if group.active:
        with _collective(group, "a barrier"):
            dist.all_reduce(torch.zeros(1))


def broadcast_object(value, group: Group, what: str = "the start of training"):
    """Rank 0's ``value`` (anything picklable), on every rank."""
    if not group.active:
        return value
    box = [value if group.is_main else None]
    with _collective(group, what):
        dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_objects(value, group: Group, what: str = "a checkpoint") -> list | None:
    """Every rank's ``value``, in rank order, on rank 0 (None on the others); ``[value]`` in one process."""
    if not group.active:
        return [value]
    gathered = [None] * group.world if group.is_main else None
    with _collective(group, what):
        dist.gather_object(value, gathered, dst=0)
    return gathered


@torch.no_grad()
def broadcast_parameters(module: torch.nn.Module, group: Group) -> None:
    """Overwrite ``module``'s parameters with rank 0's (they should already be equal: the same seed)."""
    if not group.active:
        return
    with _collective(group, "the parameter broadcast"):
        for parameter in module.parameters():
            dist.broadcast(parameter.data, src=0)


@torch.no_grad()
def average_gradients(parameters, group: Group) -> None:
    """Replace each parameter's gradient by the mean over the ranks (all-reduce of one flat buffer per dtype,
    divided by the world). With each rank's loss a mean over its equal share of the batch, that is the gradient
    of the mean over the whole batch. A gradient that is None on some ranks counts as zero there; one that is
    None on every rank stays None (so Adam skips that parameter, as in one process)."""
    if not group.active:
        return
    parameters = [p for p in parameters if p.requires_grad]
    if not parameters:
        return
    with _collective(group, "the gradient average"):
        present = torch.tensor([p.grad is not None for p in parameters], dtype=torch.float32,
                               device=parameters[0].device)
        dist.all_reduce(present)
        by_dtype: dict[torch.dtype, list[torch.nn.Parameter]] = {}
        for parameter, count in zip(parameters, present.tolist()):
            if count:  # the same on every rank, so every rank builds the same buffers in the same order
                by_dtype.setdefault(parameter.dtype, []).append(parameter)
        for same in by_dtype.values():
            flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in same])
            dist.all_reduce(flat)
            flat /= group.world
            for parameter, mean in zip(same, flat.split([p.numel() for p in same])):
                if parameter.grad is None:
                    parameter.grad = mean.view_as(parameter).clone()
                else:
                    parameter.grad.copy_(mean.view_as(parameter))


def all_true(flag: bool, group: Group) -> bool:
    """Whether ``flag`` holds on every rank (e.g. every rank's loss is finite)."""
    if not group.active:
        return flag
    value = torch.tensor([int(bool(flag))])
    with _collective(group, "the loss check"):
        dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value)


def agree_on_seconds(seconds: float, flag: bool, group: Group) -> tuple[float, bool]:
    """Rank 0's training seconds and ``flag`` (its checkpoint decision), on every rank: one tiny broadcast, so
    the learning-rate schedule, the time budget and the checkpoints follow one clock."""
    if not group.active:
        return seconds, flag
    values = torch.tensor([seconds, float(flag)], dtype=torch.float64)
    with _collective(group, "the clock"):
        dist.broadcast(values, src=0)
    return float(values[0]), bool(values[1])


@torch.no_grad()
def combine_grid_max(grid, step_size: float, group: Group) -> None:
    """After each rank refreshed ``grid`` from its own random probes: every rank takes the cell-wise maximum of
    the ranks' densities and recomputes occupancy from it, so all ranks skip the same space."""
    if not group.active:
        return
    with _collective(group, "the occupancy-grid refresh"):
        dist.all_reduce(grid.density, op=dist.ReduceOp.MAX)
    grid.refresh_occupancy(step_size)


class Rendezvous:
    """Rank 0 prepares a command's work (checks its input, takes the run folder's lock, loads) while the other
    ranks wait; then it sends them what they need (:meth:`start`), or why it stopped (:meth:`abort`), so they
    stop with that reason rather than a timeout. In one process every method returns at once."""

    def __init__(self, group: Group = SINGLE, what: str = "training"):
        self.group, self.what, self.started = group, what, False

    @property
    def is_main(self) -> bool:
        return self.group.is_main

    @property
    def world(self) -> int:
        return self.group.world

    def start(self, payload) -> None:
        """Rank 0, once ready: send the other ranks ``payload`` (anything picklable)."""
        broadcast_object(("ready", payload), self.group, f"the start of {self.what}")
        self.started = True

    def abort(self, error: BaseException) -> None:
        """Rank 0 failed before :meth:`start`: tell the other ranks why, so they stop now rather than time out."""
        if self.group.active and self.is_main and not self.started:
            self.started = True
            with contextlib.suppress(RunError):
                broadcast_object(("failed", f"{type(error).__name__}: {_first_line(error)}"), self.group,
                                 f"the start of {self.what}")

    def wait_for_start(self):
        """The other ranks: rank 0's payload once it is ready; RunError if it failed."""
        status, payload = broadcast_object(None, self.group, f"the start of {self.what}")
        self.started = True
        if status != "ready":
            raise RunError(f"process {self.group.rank} of {self.world}: process 0 stopped before {self.what} "
                           f"({payload})")
        return payload

    def in_turns(self, items: list, work: Callable) -> Iterator:
        """``work(item)`` for every item, the ranks taking turns (round r: rank k does item ``r * world + k``);
        rank 0 gets every result in the order of ``items``, the others none. A rank whose work raised makes every
        rank stop at the end of that round: it with its own error, the others with a RunError."""
        for start in range(0, len(items), self.world):
            index = start + self.group.rank
            failure, result = None, None
            if index < len(items):
                try:
                    result = work(items[index])
                except BaseException as error:  # told to the others below, then raised here
                    failure = error
            if not all_true(failure is None, self.group):
                if failure is not None:
                    raise failure
                raise RunError(f"process {self.group.rank} of {self.world}: another process failed during "
                               f"{self.what}; its own message says why")
            gathered = gather_objects(result, self.group, self.what)
            if self.is_main:
                yield from gathered[:len(items) - start]


class TrainSync(Rendezvous):
    """What the training loop (:mod:`pipeline.train`) asks of the other ranks. In one process (:data:`SINGLE`)
    each method does exactly what the loop did before there were ranks: it returns its input or calls
    ``model.before_step``, nothing else."""

    def __init__(self, group: Group = SINGLE):
        super().__init__(group, "training")

    def share(self, num_rays: int) -> slice:
        """This rank's slice of a batch of ``num_rays`` (a multiple of the world) that every rank drew alike."""
        size = num_rays // self.world
        return slice(self.group.rank * size, (self.group.rank + 1) * size)

    def mean(self, value: float) -> float:
        """The mean of ``value`` over the ranks (e.g. samples per ray, which sets the next batch's size)."""
        if not self.group.active:
            return value
        total = torch.tensor([value], dtype=torch.float64)
        with _collective(self.group, "the batch size"):
            dist.all_reduce(total)
        return float(total) / self.world

    def whole_batch(self, values: Tensor, num_rays: int) -> Tensor:
        """Per-ray ``values`` of this rank's share, on every rank as the whole batch's ``[num_rays]`` (the sum of
        the ranks' shares, each padded with zeros: exact)."""
        if not self.group.active:
            return values
        whole = torch.zeros(num_rays, dtype=values.dtype, device=values.device)
        whole[self.share(num_rays)] = values
        with _collective(self.group, "the error map's update"):
            dist.all_reduce(whole)
        return whole

    def checkpoint(self, payload: dict) -> dict:
        """The checkpoint to write: ``payload`` (rank 0's state: every rank's is the same) and the world size."""
        return {**payload, "world_size": self.world}

    def start_model(self, model: torch.nn.Module) -> None:
        broadcast_parameters(model, self.group)

    def before_step(self, model, step: int, progress: float) -> None:
        """``model.before_step``; each occupancy grid it refreshed (the renderer's, a decomposition's dynamic
        one) is combined over the ranks."""
        if not self.group.active:  # one process: nothing to combine, no walk over the modules each step
            model.before_step(step, progress)
            return
        grids = [(grid, grid.occupied) for grid in model.modules() if isinstance(grid, OccupancyGrid)]
        model.before_step(step, progress)
        for grid, occupied in grids:
            if grid.occupied is not occupied:  # update() sets a new tensor
                combine_grid_max(grid, model.step_size, self.group)

    def all_finite(self, finite: bool) -> bool:
        return all_true(finite, self.group)

    def average_gradients(self, parameters) -> None:
        average_gradients(parameters, self.group)

    def agree(self, seconds: float, checkpoint_due: bool) -> tuple[float, bool]:
        return agree_on_seconds(seconds, checkpoint_due, self.group)

    def record(self, config) -> dict:
        """What config.json says of the ranks (nothing in one process)."""
        if not self.group.active:
            return {}
        return {"distributed": {"world_size": self.world, "backend": self.group.backend,
                                "batch_rays_per_rank": config.batch_rays // self.world,
                                "timeout_s": self.group.timeout_s}}
