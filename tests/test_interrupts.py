"""Signals from outside: SIGTERM saves a training checkpoint and leaves no staged folder of an ingest behind;
SIGKILL (no cleanup possible) leaves nothing that blocks a re-run or corrupts a checkpoint."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset
from pipeline.run import load_checkpoint, read_log

pytestmark = pytest.mark.slow  # real processes: start-up, training and SfM
ROOT = Path(__file__).resolve().parents[1]
TRAIN = ["--model", "fast", "--preset", "small", "--batch-rays", "256", "--log-every", "1", "--quiet"]


def _vidnerf(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cli.main", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(condition, seconds: float = 120.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting for the process")
        time.sleep(0.1)


def _logged_steps(run: Path) -> list[int]:
    return [record["step"] for record in read_log(run)]


def _start_training(scene: Path, run: Path, logged: int) -> subprocess.Popen:
    """A long training (no checkpoint due by steps or time) once it has logged ``logged`` steps."""
    process = _vidnerf("train", "--data", str(scene), "--out", str(run), "--steps", "100000",
                       "--checkpoint-minutes", "60", *TRAIN)
    _wait_for(lambda: len(_logged_steps(run)) >= logged or process.poll() is not None)
    return process


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("interrupts") / "scene"
    make_synthetic_dataset(SyntheticConfig(num_frames=6, width=32, height=24, dynamic=False, supersample=1), out,
                           show_progress=False)
    return out


def test_sigterm_during_training_saves_a_checkpoint_that_resumes(scene, tmp_path):
    run = tmp_path / "run"
    process = _start_training(scene, run, logged=3)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert len(err.strip().splitlines()) == 1 and "SIGTERM" in err and "Traceback" not in err, err
    state = load_checkpoint(run, torch.device("cpu"))  # written on the signal: no step-count checkpoint was due
    assert state["step"] >= 3 and state["step"] >= max(_logged_steps(run))
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]
    target = state["step"] + 2
    resumed = _vidnerf("train", "--out", str(run), "--resume", "--steps", str(target), "--quiet")
    assert resumed.wait(timeout=120) == 0, resumed.stderr.read()
    assert _logged_steps(run) == list(range(1, target + 1))


def test_a_run_killed_before_its_first_checkpoint_does_not_block_a_plain_rerun(scene, tmp_path):
    run = tmp_path / "run"
    process = _start_training(scene, run, logged=2)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    assert not (run / "checkpoint.pt").exists() and (run / "config.json").exists()  # a half-run
    rerun = _vidnerf("train", "--data", str(scene), "--out", str(run), "--steps", "2", *TRAIN)
    assert rerun.wait(timeout=120) == 0, rerun.stderr.read()
    assert _logged_steps(run) == [1, 2]


def test_sigterm_during_ingest_leaves_nothing_behind(tmp_path):
    make_synthetic_dataset(SyntheticConfig(num_frames=36, width=320, height=240, dynamic=False, supersample=1),
                           tmp_path / "video", show_progress=False)
    out = tmp_path / "data"
    process = _vidnerf("ingest", str(tmp_path / "video" / "video.mp4"), "--out", str(out), "--quiet")
    _wait_for(lambda: any(tmp_path.glob(".data.*.partial")) or process.poll() is not None)
    time.sleep(1.0)  # into SIFT extraction (pycolmap's C++): the signal is handled when the call returns
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    assert len(err.strip().splitlines()) == 1 and "SIGTERM" in err and "Traceback" not in err, err
    assert not out.exists() and not list(tmp_path.glob(".data.*"))
