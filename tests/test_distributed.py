"""Training on several processes (pipeline.distributed): gradients average to the one-process gradient, only rank 0
writes, a run moves between world sizes, a dead rank gives the others one line instead of a hang, and with no
torchrun environment every helper is a no-op.

Ranks are real processes (spawned, gloo on 127.0.0.1 at a free port). Every collective has a short time limit
(VIDNERF_DIST_TIMEOUT) and every join a deadline, so no test can hang.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import socket
import time
import traceback
from pathlib import Path

import pytest
import torch

import pipeline.distributed as distributed
from cli.main import build_parser, main
from geometry import InputError, RunError
from models.occupancy import OccupancyGrid
from pipeline.train import TrainConfig, train

COLLECTIVE_TIMEOUT_S = 20  # per collective, in the ranks
JOIN_TIMEOUT_S = 180  # for all ranks of one test to finish (a loaded 2-core machine starts them slowly)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_entry(rank: int, world: int, port: int, timeout: float, out: str, fn, args: tuple) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world),
                      **{distributed.TIMEOUT_VARIABLE: str(timeout)})
    try:
        result = {"ok": fn(rank, *args)}
    except BaseException as error:  # what the rank raised, for the test to read
        result = {"error": f"{type(error).__name__}: {error}", "traceback": traceback.format_exc()}
    torch.save(result, Path(out) / f"rank{rank}.pt")


def run_ranks(tmp_path: Path, fn, args: tuple = (), world: int = 2, timeout: float = COLLECTIVE_TIMEOUT_S) -> list:
    """Run ``fn(rank, *args)`` in ``world`` spawned ranks; each rank's ``{"ok": result}`` or ``{"error": ...}``
    (None for a rank that wrote nothing, e.g. one that called os._exit)."""
    out = tmp_path / f"ranks-{time.monotonic_ns()}"
    out.mkdir()
    context, port = multiprocessing.get_context("spawn"), free_port()
    processes = [context.Process(target=_rank_entry, args=(r, world, port, timeout, str(out), fn, args))
                 for r in range(world)]
    for p in processes:
        p.start()
    deadline = time.monotonic() + JOIN_TIMEOUT_S
    try:
        for p in processes:
            p.join(max(0.0, deadline - time.monotonic()))
        assert not any(p.is_alive() for p in processes), f"ranks still running after {JOIN_TIMEOUT_S} s"
    finally:
        for p in processes:
            if p.is_alive():
                p.kill()
                p.join(5)
    return [torch.load(out / f"rank{r}.pt", weights_only=False) if (out / f"rank{r}.pt").exists() else None
            for r in range(world)]


def ok(results: list) -> list:
    for r, result in enumerate(results):
        assert result is not None and "ok" in result, f"rank {r}: {result and result.get('traceback')}"
    return [result["ok"] for result in results]


@pytest.fixture(scope="module")
def scene(synthetic_scene) -> Path:
    return synthetic_scene  # conftest's tiny static scene


def _config(scene: Path, **kw) -> TrainConfig:
    # a grid refresh every 2 steps on half the cells: the ranks probe different cells, so the MAX combine matters
    base = dict(data=str(scene), model="fast", preset="small", steps=6, batch_rays=64, log_every=1,
                checkpoint_every=3, model_overrides={"update_every": 2, "probe_fraction": 0.5})
    return TrainConfig(**{**base, **kw})


# -- 1. the gradient average -------------------------------------------------------------------------------------

class TwoDtypes(torch.nn.Module):
    """A small MLP with a float64 gain (a second flat buffer) and a parameter no loss uses (its grad stays None)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))
        self.gain = torch.nn.Parameter(torch.linspace(0.5, 1.5, 3, dtype=torch.float64))
        self.unused = torch.nn.Parameter(torch.zeros(2))

    def loss(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:  # a mean over rays
        return ((self.mlp(x) * self.gain.float() - y) ** 2).mean()


def _rays(n: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return torch.randn(n, 3, generator=g), torch.rand(n, 3, generator=g)


def _half_gradient(rank: int) -> dict:
    group = distributed.init_from_environment()
    model, (x, y) = TwoDtypes(), _rays()
    half = slice(rank * 32, (rank + 1) * 32)
    model.loss(x[half], y[half]).backward()
    distributed.average_gradients(model.parameters(), group)
    return {name: None if p.grad is None else p.grad.clone() for name, p in model.named_parameters()}


def test_the_gradient_averaged_over_two_ranks_on_half_the_rays_each_is_the_gradient_on_all_of_them(tmp_path):
    model, (x, y) = TwoDtypes(), _rays()
    model.loss(x, y).backward()
    expected = {name: p.grad for name, p in model.named_parameters()}
    for grads in ok(run_ranks(tmp_path, _half_gradient)):
        assert grads["unused"] is None and expected["unused"] is None
        assert grads["gain"].dtype == torch.float64
        for name in ("mlp.0.weight", "mlp.0.bias", "mlp.2.weight", "mlp.2.bias", "gain"):
            # (mean of 32 + mean of 32) / 2 equals the mean of 64 exactly in real numbers; in float32 the sums run
            # in another order, a few ulps (~1e-7 relative) apart per term: 1e-5 leaves room, a wrong factor
            # (a sum instead of a mean: 2x) or one rank's half alone (~50% off) is far outside it
            torch.testing.assert_close(grads[name], expected[name], rtol=1e-5, atol=1e-7)


# -- 2. only rank 0 writes; the run moves between world sizes ----------------------------------------------------

def _fingerprint(model: torch.nn.Module) -> str:
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        digest.update(name.encode() + tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _train_rank(rank: int, config: TrainConfig, run: Path, resume: bool) -> dict:
    import pipeline.train_loop as trainer

    seen, loop = {}, trainer.run_loop

    def keep_state(state, *args, **kwargs):
        seen["state"] = state
        return loop(state, *args, **kwargs)

    trainer.run_loop = keep_state
    summary = train(config, run, resume=resume, show_progress=False, given={"steps"} if resume else None)
    return {"summary": summary, "model": _fingerprint(seen["state"].model)}


def _files(run: Path) -> set[str]:
    return {str(p.relative_to(run)) for p in run.rglob("*")}


@pytest.mark.slow
def test_two_ranks_write_what_one_process_writes_and_the_run_resumes_on_one(scene, tmp_path):
    single, run = tmp_path / "single", tmp_path / "run"
    train(_config(scene), single, show_progress=False)
    results = ok(run_ranks(tmp_path, _train_rank, (_config(scene), run, False)))
    # the weights and the occupancy grid (a buffer) are the same on both ranks after every step's averaging
    assert results[0]["model"] == results[1]["model"]
    assert results[0]["summary"]["step"] == results[1]["summary"]["step"] == 6
    assert _files(run) == _files(single)  # rank 1 created nothing, and nothing is missing
    config = json.loads((run / "config.json").read_text())
    assert config["distributed"]["world_size"] == 2 and config["distributed"]["batch_rays_per_rank"] == 32
    assert config["train"]["batch_rays"] == 64  # the global batch, as given
    saved = torch.load(run / "checkpoint.pt", weights_only=True)
    assert saved["world_size"] == 2 and "ranks" not in saved  # every rank's state is rank 0's
    assert [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()] == list(
        range(1, 7))

    train(_config(scene, steps=9), run, resume=True, show_progress=False, given={"steps"})  # on one process
    saved = torch.load(run / "checkpoint.pt", weights_only=True)
    assert saved["step"] == 9 and saved["world_size"] == 1
    assert [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()] == list(
        range(1, 10))


def _weights_rank(rank: int, config: TrainConfig, run: Path) -> dict:
    train(config, run, show_progress=False)
    return {"step": 1}  # rank 0 saved the checkpoint; the test reads it


@pytest.mark.slow
@pytest.mark.parametrize("error_sampling", [0.0, 0.5])
def test_two_ranks_train_what_one_process_trains_on_the_same_global_batches(scene, tmp_path, error_sampling):
    """A step's batch is drawn from (seed, step) alone and each rank keeps its half, so with a fixed batch
    (target_samples off) two ranks see one process's rays. The gradient average then equals the one-process
    gradient up to float32 summation order (two means of 32 against one of 64: ~1e-7 relative), and after 20
    Adam steps the parameters agree to 1e-4; a rank's half alone, or a sum instead of a mean, moves them by the
    learning rate (1e-2) a step. The occupancy grid (a threshold) must not flip a cell either. With half of each
    batch drawn by error, the ranks' summed errors keep one map, the one process's: the same tiles seen."""
    from pipeline.evaluate import evaluate

    config = _config(scene, steps=20, target_samples=0, checkpoint_every=20, error_sampling=error_sampling)
    train(config, tmp_path / "one", show_progress=False)
    ok(run_ranks(tmp_path, _weights_rank, (config, tmp_path / "two")))
    one, two = (torch.load(tmp_path / name / "checkpoint.pt", weights_only=True) for name in ("one", "two"))
    assert one["step"] == two["step"] == 20
    for key, tensor in one["model"].items():
        if tensor.is_floating_point():
            torch.testing.assert_close(two["model"][key], tensor, rtol=0, atol=1e-4, msg=key)
        else:
            assert torch.equal(two["model"][key], tensor), key
    if error_sampling:
        assert torch.equal(two["error_map"]["seen"], one["error_map"]["seen"])
        torch.testing.assert_close(two["error_map"]["error"], one["error_map"]["error"], rtol=1e-3, atol=1e-5)
    scores = [evaluate(tmp_path / name, "test", show_progress=False)["psnr"] for name in ("one", "two")]
    assert abs(scores[0] - scores[1]) < 0.05, scores


@pytest.mark.slow
def test_a_one_process_run_resumes_on_two_ranks(scene, tmp_path):
    run = tmp_path / "run"
    train(_config(scene, steps=3), run, show_progress=False)
    results = ok(run_ranks(tmp_path, _train_rank, (_config(scene, steps=6), run, True)))
    assert results[0]["model"] == results[1]["model"] and results[0]["summary"]["step"] == 6
    saved = torch.load(run / "checkpoint.pt", weights_only=True)
    assert saved["step"] == 6 and saved["world_size"] == 2
    assert [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()] == list(
        range(1, 7))


# -- 3. a dead rank ------------------------------------------------------------------------------------------------

def _train_rank_dies(rank: int, config: TrainConfig, run: Path) -> dict:
    import pipeline.train_loop as trainer

    original, calls = trainer.sample_batch, []

    def dies_at_step_4(*args, **kwargs):
        calls.append(1)
        if rank == 1 and len(calls) == 4:
            os._exit(7)  # as a killed process: no exception, no cleanup, no goodbye to the others
        return original(*args, **kwargs)

    trainer.sample_batch = dies_at_step_4
    return train(config, run, show_progress=False)


@pytest.mark.slow
def test_a_rank_that_dies_mid_training_stops_the_other_with_one_line_not_a_hang(scene, tmp_path):
    run, timeout = tmp_path / "run", 8
    started = time.monotonic()
    results = run_ranks(tmp_path, _train_rank_dies, (_config(scene, steps=50, checkpoint_every=3), run),
                        timeout=timeout)
    assert results[1] is None  # it died without a word
    error = results[0]["error"]
    assert error.startswith("RunError: process 0 of 2 lost the others during ") and "\n" not in error
    assert "checkpoint of step 3 kept" in error  # the last checkpoint both ranks reached
    assert time.monotonic() - started < JOIN_TIMEOUT_S
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 3


# -- 4. one process: nothing changes -----------------------------------------------------------------------------

def test_without_torchrun_every_helper_is_a_no_op(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    threads = torch.get_num_threads()
    group = distributed.init_from_environment()
    assert group is distributed.SINGLE and not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert distributed.init_from_environment() is distributed.SINGLE
    assert torch.get_num_threads() == threads
    model, (x, y) = TwoDtypes(), _rays()
    model.loss(x, y).backward()
    grads = {name: p.grad for name, p in model.named_parameters()}
    before = {name: None if g is None else g.clone() for name, g in grads.items()}
    distributed.average_gradients(model.parameters(), group)
    distributed.broadcast_parameters(model, group)
    distributed.barrier(group)
    for name, p in model.named_parameters():
        assert p.grad is grads[name]  # the very tensors, untouched
        assert (p.grad is None and before[name] is None) or torch.equal(p.grad, before[name])
    assert distributed.agree_on_seconds(1.25, True, group) == (1.25, True)
    assert distributed.all_true(False, group) is False
    assert distributed.broadcast_object({"a": 1}, group) == {"a": 1}
    assert distributed.gather_objects(3, group) == [3]
    grid = OccupancyGrid(torch.tensor([[-1.0] * 3, [1.0] * 3]), resolution=8)
    grid.update(lambda p, t: (p.norm(dim=-1) < 0.5).float() * 50, step_size=0.05)
    density, occupied = grid.density.clone(), grid.occupied
    distributed.combine_grid_max(grid, 0.05, group)
    assert grid.occupied is occupied and torch.equal(grid.density, density)
    sync = distributed.TrainSync(group)
    payload = {"step": 4, "batch_rays": 64}
    assert sync.checkpoint(payload) == {**payload, "world_size": 1}
    assert sync.share(64) == slice(0, 64) and sync.mean(2.5) == 2.5 and sync.record(_config(Path("x"))) == {}


@pytest.mark.slow
def test_a_one_process_run_is_the_same_with_world_size_1_as_without(scene, tmp_path, monkeypatch):
    # torchrun --nproc-per-node 1 sets WORLD_SIZE=1: the run must be the one-process run, bit for bit
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    train(_config(scene, steps=4), tmp_path / "plain", show_progress=False)
    monkeypatch.setenv("WORLD_SIZE", "1")
    train(_config(scene, steps=4), tmp_path / "world1", show_progress=False)
    plain, world1 = (torch.load(tmp_path / name / "checkpoint.pt", weights_only=True) for name in ("plain", "world1"))
    for key, tensor in plain["model"].items():
        assert torch.equal(tensor, world1["model"][key]), key
    assert plain["batch_rays"] == world1["batch_rays"] and plain["step"] == world1["step"] == 4


def test_occupancy_refreshed_from_combined_densities_marks_the_cells_above_the_threshold():
    """What every rank does after the MAX of the ranks' densities: one dense cell (alpha 1 - e^-2.5 > 0.01) among
    empty ones is the only occupied cell, its 3x3x3 neighbourhood with ``dilate``; the box is that cell's."""
    for dilate, expected in ((False, 1), (True, 27)):
        grid = OccupancyGrid(torch.tensor([[-1.0] * 3, [1.0] * 3]), resolution=8, dilate=dilate)
        grid.density.zero_()
        grid.density[0, 3, 4, 5] = 50.0
        grid.refresh_occupancy(step_size=0.05)
        assert int(grid.occupied.sum()) == expected and bool(grid.occupied[0, 3, 4, 5])
        if not dilate:  # cell (3, 4, 5) of 8 over [-1, 1]: [-0.25, -0.0] x [0, 0.25] x [0.25, 0.5]
            assert torch.allclose(grid.occupied_aabb, torch.tensor([[-0.25, 0.0, 0.25], [0.0, 0.25, 0.5]]))


def test_step_seeds_differ_and_step_0_keeps_the_seed():
    assert distributed.batch_seed(5, 0) == 5
    seeds = {distributed.batch_seed(5, s, stream) for stream in range(2) for s in (0, 1, 100)}
    assert len(seeds) == 6 and all(0 <= s < 2**63 for s in seeds)


def test_a_batch_that_does_not_split_over_the_ranks_is_refused_with_what_to_use():
    assert distributed.split(64, 2, "--batch-rays") == 32
    with pytest.raises(InputError, match=r"--batch-rays 100 does not split evenly over 3 processes; use 99 or 102"):
        TrainConfig(data="x", batch_rays=100, lr=1e-2, lr_final=1e-3).validate(world=3)


def test_bad_distributed_environment_gives_one_line(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(InputError, match="MASTER_ADDR"):
        distributed.init_from_environment()
    with pytest.raises(InputError, match=distributed.TIMEOUT_VARIABLE):
        distributed.timeout_seconds({distributed.TIMEOUT_VARIABLE: "soon"})
    assert distributed.timeout_seconds({}) == 300


def test_a_rank_that_cannot_reach_the_rendezvous_times_out_with_one_line(monkeypatch):
    # rank 1 of 2 against a port where nobody listens, with a 2-second limit
    environ = {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_WORLD_SIZE": "1", "MASTER_ADDR": "127.0.0.1",
               "MASTER_PORT": str(free_port()), distributed.TIMEOUT_VARIABLE: "2"}
    for name, value in environ.items():
        monkeypatch.setenv(name, value)
    threads = torch.get_num_threads()
    try:
        with pytest.raises(RunError, match=r"process 1 of 2 could not reach the rendezvous at 127\.0\.0\.1:\d+ "
                                           r"within 2 s") as caught:
            distributed.init_from_environment()
    finally:
        torch.set_num_threads(threads)
    assert "\n" not in str(caught.value)


def test_train_nproc_0_is_refused_in_one_line(capsys, tmp_path):
    assert main(["train", "--data", str(tmp_path), "--nproc", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["vidnerf train: error: --nproc must be at least 1, got 0"]


def test_the_torchrun_command_line_parses_back_to_the_same_arguments():
    from cli.launch import train_argv
    from cli.runs import TRAIN_FLAGS

    parser = build_parser()
    args = parser.parse_args(["train", "--data", "d", "--out", "r", "--steps", "7", "--lr", "0.0123456789",
                              "--max-minutes", "1.5", "--resume", "--quiet", "--nproc", "2"])
    again = parser.parse_args(train_argv(args, TRAIN_FLAGS))
    assert {**vars(again), "run": None, "nproc": 2} == {**vars(args), "run": None}


@pytest.mark.slow
def test_train_nproc_2_relaunches_through_torchrun_and_writes_one_run(scene, tmp_path):
    import subprocess
    import sys

    run = tmp_path / "run"
    command = [sys.executable, "-m", "cli.main", "train", "--data", str(scene), "--out", str(run), "--model", "fast",
               "--preset", "small", "--batch-rays", "64", "--steps", "4", "--quiet", "--nproc", "2"]
    env = {**os.environ, distributed.TIMEOUT_VARIABLE: str(3 * COLLECTIVE_TIMEOUT_S)}  # two fresh interpreters start
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=JOIN_TIMEOUT_S,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("step 4,") == 1  # rank 0 alone reports
    assert json.loads((run / "config.json").read_text())["distributed"]["world_size"] == 2
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4


# -- 5. evaluation and orbit rendering take turns -----------------------------------------------------------------

def _turns(rank: int, fail_at: int | None) -> dict:
    """Rank k squares items k, k + 2, ...; with ``fail_at`` rank 1 raises at that item."""
    group = distributed.init_from_environment()
    rendezvous = distributed.Rendezvous(group, "a test")
    done = []

    def square(item: int) -> int:
        done.append(item)
        if rank == 1 and item == fail_at:
            raise ValueError(f"item {item} is bad")
        return item * item

    try:
        results = list(rendezvous.in_turns(list(range(7)), square))
    except (ValueError, RunError) as error:
        return {"error": f"{type(error).__name__}: {error}", "done": done}
    return {"results": results, "done": done}


def test_ranks_take_turns_and_rank_0_gets_every_result_in_order(tmp_path):
    first, second = ok(run_ranks(tmp_path, _turns, (None,)))
    assert first == {"results": [i * i for i in range(7)], "done": [0, 2, 4, 6]}
    assert second == {"results": [], "done": [1, 3, 5]}
    assert list(distributed.Rendezvous().in_turns([1, 2, 3], lambda x: -x)) == [-1, -2, -3]  # one process


def test_a_rank_whose_turn_fails_stops_every_rank_at_that_round(tmp_path):
    first, second = ok(run_ranks(tmp_path, _turns, (3,)))
    assert second == {"error": "ValueError: item 3 is bad", "done": [1, 3]}
    assert first["error"].startswith("RunError: process 0 of 2: another process failed during a test")
    assert first["done"] == [0, 2]  # it stopped in the round that failed, not at a timeout later


def _command_rank(rank: int, command: list[str]) -> int:
    return main(command)


@pytest.mark.slow
def test_two_ranks_evaluate_and_render_an_orbit_as_one_process_does(scene, tmp_path):
    import imageio.v3 as iio

    run = tmp_path / "run"
    train(_config(scene), run, show_progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each of the two ranks on a machine of two or three cores
    try:
        assert main(["eval", str(run), "--split", "test", "--quiet"]) == 0
        assert main(["render-orbit", str(run), "--frames", "5", "--quiet"]) == 0
    finally:
        torch.set_num_threads(threads)
    single = {p.name: p.read_bytes() for p in (run / "eval" / "test").iterdir()}
    videos = {name: iio.imread(run / name) for name in ("orbit.mp4", "orbit_depth.mp4")}
    one = json.loads((run / "eval" / "test" / "metrics.json").read_text())
    for p in run.glob("orbit*"):
        p.unlink()
    codes = ok(run_ranks(tmp_path, _command_rank, (["eval", str(run), "--split", "test", "--quiet"],)))
    codes += ok(run_ranks(tmp_path, _command_rank, (["render-orbit", str(run), "--frames", "5", "--quiet"],)))
    assert codes == [0, 0, 0, 0]
    two = json.loads((run / "eval" / "test" / "metrics.json").read_text())
    assert {p.name for p in (run / "eval" / "test").iterdir()} == set(single)
    images = [name for name in single if name.endswith(".png") and "psnr_vs_time" not in name]
    assert len(images) >= 3 and all((run / "eval" / "test" / name).read_bytes() == single[name] for name in images)
    assert [e["name"] for e in two["per_image"]] == [e["name"] for e in one["per_image"]]
    for key in ("psnr", "psnr_pooled", "ssim", "ssim_valid"):
        assert two[key] == pytest.approx(one[key], abs=1e-9), key
    for name, frames in videos.items():
        assert frames.shape[0] == 5 and (iio.imread(run / name) == frames).all(), name
