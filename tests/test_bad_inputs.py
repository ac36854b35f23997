"""The bad-input catalogue (issue 22): every case exits 2 (bad input) or 1 (a run that failed) with one line on
stderr and no traceback, and leaves the inputs and any earlier output exactly as they were.

Each case is ``(argv, code, message regex)`` built from small fixtures: a 6-frame 16x16 synthetic scene, a run
trained for 2 steps on it, a folder of photos and a truncated video. Run in-process through ``cli.main.main``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from pipeline.data.synthetic import SyntheticConfig, render_synthetic_video, write_synthetic_video
from pipeline.outputs import LOCK, locked

TRAIN = ["--model", "fast", "--preset", "small", "--batch-rays", "64", "--quiet"]


def tree_digest(*paths: Path) -> dict[str, str]:
    """Every file under ``paths`` (hidden ones included) -> its content's hash: what "untouched" compares."""
    digest = {}
    for root in paths:
        root = Path(root)
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for path in files:
            if path.name != LOCK:
                digest[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return digest


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad_inputs")
    scene = root / "scene"
    video = render_synthetic_video(SyntheticConfig(num_frames=6, width=16, height=16, supersample=1), False)
    write_synthetic_video(video, scene)
    run = root / "run"
    assert main(["train", "--data", str(scene), "--out", str(run), "--steps", "2", *TRAIN]) == 0
    nerf_run = root / "nerf_run"
    assert main(["train", "--data", str(scene), "--out", str(nerf_run), "--steps", "1", "--model", "nerf",
                 "--preset", "tiny", "--batch-rays", "16", "--quiet"]) == 0
    photos = root / "photos"
    photos.mkdir()
    for path in sorted((scene / "images").glob("*.png"))[:3]:
        shutil.copy(path, photos / path.name)
    (photos / "notes.txt").write_text("the user's own notes")
    truncated = root / "truncated.mp4"
    _truncated_video(truncated, keep=0.45)
    tiny = root / "tiny"
    tiny.mkdir()
    import imageio.v3 as iio

    iio.imwrite(tiny / "one_row.png", np.zeros((1, 7, 3), np.uint8))
    iio.imwrite(tiny / "one_pixel.png", np.zeros((1, 1, 3), np.uint8))
    user = root / "user_folder"
    user.mkdir()
    (user / "keep.txt").write_text("user data")
    return {"root": root, "scene": scene, "run": run, "nerf_run": nerf_run, "photos": photos, "truncated": truncated,
            "tiny": tiny, "user": user}


def _truncated_video(path: Path, keep: float, frames: int = 24) -> None:
    """An mp4 with its index first (faststart), cut after ``keep`` of its bytes: the container still claims
    ``frames`` frames, fewer decode."""
    import imageio.v3 as iio

    pixels = (np.random.default_rng(0).random((frames, 32, 32, 3)) * 255).astype(np.uint8)
    full = path.with_suffix(".full.mp4")
    iio.imwrite(full, pixels, fps=10, codec="libx264", macro_block_size=1, ffmpeg_params=["-movflags", "+faststart"])
    data = full.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    full.unlink()


def _broken_scene(world, tmp_path: Path, edit) -> Path:
    broken = tmp_path / "broken"
    shutil.copytree(world["scene"], broken)
    meta = json.loads((broken / "transforms.json").read_text())
    meta = edit(meta) or meta
    (broken / "transforms.json").write_text(json.dumps(meta))
    return broken


def _set_frame(key, value, frame=1):
    return lambda m: m["frames"][frame].__setitem__(key, value)


def _set_top(key, value):
    return lambda m: m.__setitem__(key, value)


# Each case: (id, argv builder (world, tmp_path) -> argv, exit code, message regex).
CASES = [
    # --out that would swallow an input or the user's own folders
    ("ingest-out-is-input", lambda w, t: ["ingest", str(w["photos"]), "--out", str(w["photos"]), "--overwrite"],
     2, "is or contains the input"),
    ("ingest-out-contains-input", lambda w, t: ["ingest", str(w["photos"]), "--out", str(w["root"]), "--overwrite"],
     2, "is or contains the input"),
    ("ingest-out-inside-input", lambda w, t: ["ingest", str(w["photos"]), "--out", str(w["photos"] / "ds"),
                                              "--overwrite"], 2, "inside the input"),
    ("ingest-out-is-cwd", lambda w, t: ["ingest", str(w["photos"]), "--out", ".", "--overwrite"], 2, "current folder"),
    ("ingest-out-is-root", lambda w, t: ["ingest", str(w["photos"]), "--out", "/", "--overwrite"], 2, "root folder"),
    ("ingest-out-is-home", lambda w, t: ["ingest", str(w["photos"]), "--out", "~", "--overwrite"], 2, "home folder"),
    ("ingest-out-user-folder", lambda w, t: ["ingest", str(w["photos"]), "--out", str(w["user"])], 2, "--overwrite"),
    ("fit-image-out-contains-image", lambda w, t: ["fit-image", str(w["photos"] / "frame_00000.png"), "--out",
                                                   str(w["photos"]), "--overwrite", "--steps", "1"],
     2, "is or contains the input"),
    ("synth-out-is-file", lambda w, t: ["synth", "--out", str(w["photos"] / "notes.txt")], 2, "is a file"),
    ("synth-out-under-a-file", lambda w, t: ["synth", "--out", str(w["photos"] / "notes.txt" / "x")], 2,
     "is a file, not a folder"),
    ("demo-out-user-folder", lambda w, t: ["demo", "--out", str(w["user"]), "--quiet"], 2, "--overwrite"),
    ("train-out-contains-data", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(w["root"]),
                                              "--overwrite", *TRAIN], 2, "is or contains the input"),
    # flags checked before any work
    ("demo-negative-minutes", lambda w, t: ["demo", "--out", str(t / "demo"), "--minutes", "-1"], 2, "--minutes"),
    ("study-static-every-0", lambda w, t: ["study-static", "--out", str(t / "study"), "--every", "0"], 2, "--every"),
    ("eval-chunk-0", lambda w, t: ["eval", str(w["run"]), "--chunk", "0", "--quiet"], 2, "--chunk"),
    ("eval-chunk-negative", lambda w, t: ["eval", str(w["run"]), "--chunk", "-5", "--quiet"], 2, "--chunk"),
    ("eval-every-0", lambda w, t: ["eval", str(w["run"]), "--every", "0", "--quiet"], 2, "--every"),
    ("eval-unknown-split", lambda w, t: ["eval", str(w["run"]), "--split", "nosuch", "--quiet"], 2, "no 'nosuch'"),
    ("eval-not-a-run", lambda w, t: ["eval", str(w["photos"]), "--quiet"], 2, "not a training run"),
    ("eval-missing-run", lambda w, t: ["eval", str(t / "nothing"), "--quiet"], 2, "not a training run"),
    ("render-chunk-0", lambda w, t: ["render-orbit", str(w["run"]), "--chunk", "0", "--quiet"], 2, "--chunk"),
    ("render-radius-0", lambda w, t: ["render-orbit", str(w["run"]), "--radius", "0", "--quiet"], 2, "--radius"),
    ("render-radius-negative", lambda w, t: ["render-orbit", str(w["run"]), "--radius", "-2", "--quiet"], 2,
     "--radius"),
    ("render-elevation-90", lambda w, t: ["render-orbit", str(w["run"]), "--elevation", "90", "--quiet"], 2,
     "--elevation"),
    ("render-frames-0", lambda w, t: ["render-orbit", str(w["run"]), "--frames", "0", "--quiet"], 2, "--frames"),
    ("render-time-outside", lambda w, t: ["render-orbit", str(w["run"]), "--time", "1.5", "--quiet"], 2, "--time"),
    ("render-sweep-static", lambda w, t: ["render-orbit", str(w["run"]), "--time-sweep", "--quiet"], 2, "dynamic"),
    ("render-layer-dynamic-of-static", lambda w, t: ["render-orbit", str(w["run"]), "--layer", "dynamic", "--quiet"],
     2, "needs a decomposition run"),
    ("render-layer-unknown", lambda w, t: ["render-orbit", str(w["run"]), "--layer", "shadow", "--quiet"], 2,
     "--layer must be one of full, static, dynamic"),
    ("eval-render-steps-0", lambda w, t: ["eval", str(w["run"]), "--render-steps-per-cell", "0", "--quiet"], 2,
     "--render-steps-per-cell must be positive"),
    ("eval-mask-threshold-1", lambda w, t: ["eval", str(w["run"]), "--mask-threshold", "1", "--quiet"], 2,
     "--mask-threshold"),
    # export
    ("export-not-a-run", lambda w, t: ["export", str(w["photos"]), "--out", str(t / "e"), "--quiet"], 2,
     "not a training run"),
    ("export-unknown-what", lambda w, t: ["export", str(w["run"]), "--out", str(t / "e"), "--what", "video",
                                          "--quiet"], 2, "--what must be one of"),
    ("export-dynamic-of-static", lambda w, t: ["export", str(w["run"]), "--out", str(t / "e"), "--what", "dynamic",
                                               "--quiet"], 2, "needs a dynamic run"),
    ("export-out-user-folder", lambda w, t: ["export", str(w["run"]), "--out", str(w["user"]), "--quiet"], 2,
     "--overwrite"),
    ("export-colmap-frame-not-ingested", lambda w, t: ["export", str(w["run"]), "--out", str(t / "e"),
                                                       "--colmap-frame", "--quiet"], 2, "needs a dataset made by"),
    ("export-voxels-8", lambda w, t: ["export", str(w["run"]), "--out", str(t / "e"), "--voxels", "8", "--quiet"], 2,
     "--voxels"),
    ("export-out-is-run", lambda w, t: ["export", str(w["run"]), "--out", str(w["run"]), "--overwrite", "--quiet"], 2,
     "is or contains the input"),
    ("train-steps-0", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(t / "r"), "--steps", "0",
                                    *TRAIN], 2, "--steps"),
    ("train-negative-lr", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(t / "r"), "--lr", "-1",
                                        *TRAIN], 2, "learning rates"),
    ("train-checkpoint-minutes-0", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(t / "r"),
                                                 "--checkpoint-minutes", "0", *TRAIN], 2, "--checkpoint-minutes"),
    ("train-unknown-model", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(t / "r"), "--model",
                                          "nosuch"], 2, "fastdyn"),
    ("train-missing-data", lambda w, t: ["train", "--data", str(t / "nothing"), "--out", str(t / "r"), *TRAIN], 2,
     "does not exist"),
    ("train-no-data", lambda w, t: ["train", "--out", str(t / "r"), *TRAIN], 2, "--data"),
    ("train-downscale-too-large", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(t / "r"),
                                                "--downscale", "64", *TRAIN], 2, "--downscale 64 is larger"),
    ("train-downscale-0", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(t / "r"), "--downscale", "0",
                                        *TRAIN], 2, "--downscale"),
    ("train-data-not-a-dataset", lambda w, t: ["train", "--data", str(w["photos"]), "--out", str(t / "r"),
                                                      *TRAIN], 2, "not a dataset"),
    ("train-existing-run", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(w["run"]), *TRAIN], 2,
     "--resume"),
    # honest resume
    ("resume-finished-run", lambda w, t: ["train", "--out", str(w["run"]), "--resume", "--quiet"], 2,
     "already finished"),
    ("resume-other-lr", lambda w, t: ["train", "--out", str(w["run"]), "--resume", "--steps", "4", "--lr", "0.5",
                                      "--quiet"], 2, r"--lr 0\.5 \(the run has"),
    ("resume-other-model-and-downscale", lambda w, t: ["train", "--out", str(w["run"]), "--resume", "--model", "nerf",
                                                       "--downscale", "2", "--steps", "4", "--quiet"], 2,
     r"--downscale 2 .*--model nerf"),
    ("resume-other-data", lambda w, t: ["train", "--data", str(w["photos"]), "--out", str(w["run"]), "--resume",
                                        "--steps", "4", "--quiet"], 2, "--data"),
    ("resume-and-overwrite", lambda w, t: ["train", "--out", str(w["run"]), "--resume", "--overwrite", "--quiet"], 2,
     "use one of them"),
    ("resume-not-a-run", lambda w, t: ["train", "--data", str(w["scene"]), "--out", str(w["user"]), "--resume",
                                       "--quiet"], 2, "not a training run"),
    # datasets: wrongly typed or impossible values, named by file and frame
    *[(f"transforms-{name}", (lambda edit: lambda w, t: ["train", "--data", str(_broken_scene(w, t, edit)), "--out",
                                                         str(t / "r"), *TRAIN])(edit), 2, message)
      for name, edit, message in [
          ("time-string", _set_frame("time", "soon"), r"frame 1: 'time' must be a finite number"),
          ("time-null", _set_frame("time", None), r"frame 1: 'time' must be a finite number"),
          ("time-nan", _set_frame("time", float("nan")), r"frame 1: 'time' must be a finite number"),
          ("time-outside", _set_frame("time", -0.5), r"frame 1: frame times must lie in \[0, 1\]"),
          ("fl_x-string", _set_top("fl_x", "500"), r"frame 0: 'fl_x' must be a finite number"),
          ("w-null", _set_top("w", None), r"missing camera field\(s\) w"),
          ("w-fraction", _set_top("w", 16.5), r"'w' must be a whole number"),
          ("near-string", _set_top("near", "x"), r"'near' must be a finite number"),
          ("frames-not-a-list", _set_top("frames", {"a": 1}), r"'frames' must be a list"),
          ("frame-not-an-object", lambda m: m["frames"].__setitem__(0, "frame.png"), r"frame 0: must be an object"),
          ("file-path-number", _set_frame("file_path", 3), r"frame 1: file_path must be a string"),
          ("aabb-flat", _set_top("aabb", [1, 2, 3]), r"'aabb' must be \[\[xmin"),
          ("aabb-min-above-max", _set_top("aabb", [[1, 0, 0], [0, 1, 1]]), r"'aabb' needs min < max"),
          ("aabb-string", _set_top("aabb", [["a", 0, 0], [1, 1, 1]]), r"'aabb' must be a finite number"),
          ("top-level-list", lambda m: [m], r"must hold a JSON object"),
      ]],
    # images and videos
    ("fit-image-one-row", lambda w, t: ["fit-image", str(w["tiny"] / "one_row.png"), "--out", str(t / "f"),
                                        "--steps", "1"], 2, r"is 7x1; an image to fit needs at least 2x2"),
    ("fit-image-one-pixel", lambda w, t: ["fit-image", str(w["tiny"] / "one_pixel.png"), "--out", str(t / "f"),
                                          "--steps", "1"], 2, r"is 1x1;"),
    ("fit-image-diverges", lambda w, t: ["fit-image", str(w["photos"] / "frame_00000.png"), "--out", str(t / "f"),
                                         "--lr", "1e30", "--steps", "5", "--size", "16", "--quiet"], 1,
     r"loss became nan at step \d; lower --lr"),
    ("fit-image-not-an-image", lambda w, t: ["fit-image", str(w["photos"] / "notes.txt"), "--out", str(t / "f")], 2,
     "not a readable image"),
    ("ingest-truncated-video", lambda w, t: ["ingest", str(w["truncated"]), "--out", str(t / "d"), "--quiet"], 2,
     r"only \d+ of the 24 frames .* truncated"),
    ("ingest-text-as-video", lambda w, t: ["ingest", str(w["photos"] / "notes.txt"), "--out", str(t / "d"),
                                           "--quiet"], 2, "cannot open"),
    ("ingest-missing", lambda w, t: ["ingest", str(t / "none.mp4"), "--out", str(t / "d"), "--quiet"], 2,
     "does not exist"),
]


@pytest.mark.parametrize("argv, code, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_gets_one_line_and_leaves_inputs_and_outputs_untouched(argv, code, message, world, tmp_path,
                                                                         capsys, monkeypatch):
    monkeypatch.setenv("HOME", str(world["root"] / "home"))
    (world["root"] / "home").mkdir(exist_ok=True)
    (world["root"] / "cwd").mkdir(exist_ok=True)
    monkeypatch.chdir(world["root"] / "cwd")
    args = argv(world, tmp_path)
    before = tree_digest(world["root"])
    listing = sorted(os.listdir(tmp_path))
    assert main(args) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert re.search(message, err), err
    assert tree_digest(world["root"]) == before  # inputs, earlier runs and the user's files as they were
    assert sorted(os.listdir(tmp_path)) == listing  # and no new output, not even an empty folder


def test_cuda_flags_without_a_gpu_are_one_line_errors(world, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: --device cuda is valid here")
    for argv in (["eval", str(world["run"])], ["render-orbit", str(world["run"])]):
        assert main([*argv, "--device", "cuda", "--quiet"]) == 2
        assert "no CUDA GPU" in capsys.readouterr().err


def test_a_checkpoint_that_does_not_match_its_config_is_named_not_a_traceback(world, tmp_path, capsys):
    mixed = tmp_path / "mixed"
    shutil.copytree(world["nerf_run"], mixed)
    shutil.copy(world["run"] / "checkpoint.pt", mixed / "checkpoint.pt")  # a fast model's weights
    assert main(["eval", str(mixed), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "does not match" in err and "config.json" in err, err
    assert not (mixed / "eval" / "test").exists()


def test_a_second_writer_of_a_run_fails_at_once_naming_the_holder(world, capsys):
    before = tree_digest(world["run"])
    with locked(world["run"], "train"):
        for argv in (["train", "--out", str(world["run"]), "--resume", "--steps", "3", "--quiet"],
                     ["eval", str(world["run"]), "--quiet"], ["render-orbit", str(world["run"]), "--quiet"]):
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert f"PID {os.getpid()}" in err and "in use" in err, err
    assert tree_digest(world["run"]) == before


def test_overwrite_replaces_only_what_vidnerf_wrote_in_a_users_folder(world, tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    (user / "config.json").write_text("{}")  # a name synth also writes: replaced
    assert main(["synth", "--out", str(user), "--frames", "2", "--width", "16", "--height", "16", "--overwrite",
                 "--quiet"]) == 0
    assert (user / "notes.txt").read_text() == "keep me"
    assert json.loads((user / "config.json").read_text())["num_frames"] == 2
    assert not (user / ".vidnerf").exists()  # not ours: a later --overwrite still only replaces its own names
    ours = tmp_path / "ours"
    assert main(["synth", "--out", str(ours), "--frames", "2", "--width", "16", "--height", "16", "--quiet"]) == 0
    (ours / "stray.txt").write_text("written into our folder by hand")
    assert main(["synth", "--out", str(ours), "--frames", "3", "--width", "16", "--height", "16", "--overwrite",
                 "--quiet"]) == 0
    assert not (ours / "stray.txt").exists() and (ours / ".vidnerf").exists()  # ours: replaced wholesale
    assert len(list((ours / "images").iterdir())) == 3


def test_leftovers_of_a_killed_process_are_removed_and_do_not_count_as_content(world, tmp_path):
    dead = 2**22 + 12345  # above Linux's default pid_max of 2^22: no such process
    out = tmp_path / "scene"
    out.mkdir()
    (out / f".checkpoint.pt.{dead}.abc123.tmp").write_bytes(b"half")
    staged = tmp_path / f".scene.{dead}.deadbeef.partial"
    staged.mkdir()
    (staged / "frame.png").write_bytes(b"x" * 100)
    assert main(["synth", "--out", str(out), "--frames", "2", "--width", "16", "--height", "16", "--quiet"]) == 0
    assert not staged.exists()
    assert not any(p.name.endswith(".tmp") for p in out.iterdir())


def test_resume_keeps_the_runs_steps_and_extends_only_when_asked(world, tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--data", str(world["scene"]), "--out", str(run), "--steps", "3", "--checkpoint-every", "2",
                 "--log-every", "1", *TRAIN]) == 0
    assert main(["train", "--out", str(run), "--resume", "--steps", "5", "--quiet"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["steps"] == 5 and config["resumed"] == [{"at_step": 3, "changed": {"steps": 5}}]
    steps = [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5]


def test_a_resume_after_a_kill_drops_the_log_lines_past_the_checkpoint(world, tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--data", str(world["scene"]), "--out", str(run), "--steps", "4", "--log-every", "1",
                 *TRAIN]) == 0
    import torch

    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["step"] = 2  # as if killed after logging steps 3 and 4 but before their checkpoint
    torch.save(state, run / "checkpoint.pt")
    assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


def _poison_from_step(monkeypatch, step: int) -> None:
    """Training targets become NaN from the ``step``-th batch on: a loss that diverges there."""
    import pipeline.train_loop as trainer

    original, calls = trainer.sample_batch, []

    def poisoned(*args, **kwargs):
        calls.append(1)
        rays, colors = original(*args, **kwargs)
        return rays, colors * float("nan") if len(calls) >= step else colors

    monkeypatch.setattr(trainer, "sample_batch", poisoned)


def test_a_new_run_that_fails_at_step_1_leaves_no_folder_and_says_nothing_was_kept(world, tmp_path, capsys,
                                                                                   monkeypatch):
    _poison_from_step(monkeypatch, 1)
    run = tmp_path / "run"
    assert main(["train", "--data", str(world["scene"]), "--out", str(run), "--steps", "4", *TRAIN]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "step 1" in err and "no checkpoint had been saved" in err, err
    assert not run.exists()


def test_overwrite_keeps_the_old_run_when_the_new_one_fails_before_its_first_checkpoint(world, tmp_path, capsys,
                                                                                        monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(world["run"], run)
    (run / "notes.txt").write_text("the user's notes on this run")
    before = tree_digest(run)
    _poison_from_step(monkeypatch, 1)
    assert main(["train", "--data", str(world["scene"]), "--out", str(run), "--steps", "4", "--overwrite",
                 *TRAIN]) == 1
    assert "no checkpoint had been saved" in capsys.readouterr().err
    assert tree_digest(run) == before and not (run / ".previous-run").exists()


def test_a_checkpoint_comes_by_time_when_steps_are_slow(world, tmp_path, capsys, monkeypatch):
    _poison_from_step(monkeypatch, 3)
    run = tmp_path / "run"
    assert main(["train", "--data", str(world["scene"]), "--out", str(run), "--steps", "10", "--checkpoint-every",
                 "1000", "--checkpoint-minutes", "1e-9", *TRAIN]) == 1
    err = capsys.readouterr().err
    assert "checkpoint of step 2 kept" in err and "--resume" in err, err
    import torch

    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 2


def test_an_interrupted_overwrite_after_a_kill_brings_the_old_run_back(world, tmp_path):
    """SIGKILL between moving the old run aside and the new run's first checkpoint: the next command that
    takes the folder restores the old run before anything else."""
    run = tmp_path / "run"
    shutil.copytree(world["run"], run)
    before = tree_digest(run)
    previous = run / ".previous-run"
    previous.mkdir()
    for name in ("config.json", "train_log.jsonl", "checkpoint.pt"):
        os.replace(run / name, previous / name)
    (run / "config.json").write_text("{}")  # the new run's, killed before its checkpoint
    assert main(["train", "--data", str(world["scene"]), "--out", str(run), *TRAIN]) == 2  # a run again: refused
    assert tree_digest(run) == before and not previous.exists()


def test_a_truncated_video_warns_with_the_numbers_and_fails_when_most_is_missing():
    from geometry.errors import InputError
    from pipeline.ingest.frames import decode_outcome

    assert decode_outcome(24, 24, Path("a.mp4")) == [] and decode_outcome(24, None, Path("a.mp4")) == []
    assert decode_outcome(23, 24, Path("a.mp4")) == []  # containers are often a frame off
    (warning,) = decode_outcome(20, 24, Path("a.mp4"))
    assert "only 20 of the 24 frames" in warning and "truncated" in warning
    with pytest.raises(InputError, match="only 10 of the 24 frames"):
        decode_outcome(10, 24, Path("a.mp4"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a folder without write permission")
def test_an_unwritable_out_is_refused_before_any_work(tmp_path, capsys):
    locked_away = tmp_path / "read_only"
    locked_away.mkdir()
    locked_away.chmod(0o500)
    try:
        assert main(["synth", "--out", str(locked_away / "scene"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "permission denied" in err and ".partial" not in err, err
    finally:
        locked_away.chmod(0o700)


def test_a_run_written_by_a_newer_version_names_it_and_an_older_one_loads(world, tmp_path, capsys):
    newer = tmp_path / "newer"
    shutil.copytree(world["run"], newer)
    config = json.loads((newer / "config.json").read_text())
    config["vidnerf"] = "9.0.0"
    config["train"]["a_setting_from_the_future"] = 1
    (newer / "config.json").write_text(json.dumps(config))
    assert main(["eval", str(newer), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "written by vidnerf 9.0.0" in err and "a_setting_from_the_future" in err, err
    older = tmp_path / "older"
    shutil.copytree(world["run"], older)
    config = json.loads((older / "config.json").read_text())
    del config["train"]["checkpoint_minutes"], config["vidnerf"]  # as a run written before these existed
    (older / "config.json").write_text(json.dumps(config))
    assert main(["eval", str(older), "--split", "train", "--quiet"]) == 0


def test_eval_renders_at_the_asked_steps_a_cell_and_a_model_without_a_grid_says_so(world, tmp_path):
    """``--render-steps-per-cell`` reaches the renderer and metrics.json names the step a render marched (the
    run's own without it); a model that marches no occupancy grid (NeRF's sampler) is one clear error."""
    import torch

    from geometry.errors import InputError
    from models.rendering import HierarchicalRenderer
    from pipeline.evaluate import evaluate
    from pipeline.loaded_run import LoadedRun, with_render_steps
    from pipeline.train_config import TrainConfig

    run = tmp_path / "run"
    shutil.copytree(world["run"], run)
    plain = evaluate(run, "train", every=3, show_progress=False)
    finer = evaluate(run, "train", every=3, show_progress=False, render_steps_per_cell=8.0)
    assert plain["render_steps_per_cell"] == pytest.approx(4.0)  # the small preset's steps a cell
    assert finer["render_steps_per_cell"] == pytest.approx(8.0)
    assert [e["mse"] for e in finer["per_image"]] != [e["mse"] for e in plain["per_image"]]
    for metrics in (plain, finer):  # the render alone is part of each image's evaluation time
        assert 0 < metrics["render_seconds_per_image"] <= metrics["seconds_per_image"]
    nerf = LoadedRun(TrainConfig(data="unused", model="nerf"), None, HierarchicalRenderer(None, None, 8, 0),
                     torch.device("cpu"), 0)
    with pytest.raises(InputError, match="march an occupancy grid"):
        with_render_steps(nerf, 3.0)
