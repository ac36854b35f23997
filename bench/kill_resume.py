"""kill -9 at a random moment of a 2-minute training, then --resume: how much work is lost, and is the checkpoint
ever corrupt? (issue 22)

Each trial trains the static ``fast`` model (preset ``small``) on the synthetic scene for ``--minutes`` with
``--checkpoint-minutes`` and a log line every step, kills the process with SIGKILL at a uniformly random moment
of that time (start-up included), then checks:
- the checkpoint, when there is one, loads (never half-written);
- work lost = training seconds of the last logged step - training seconds of the checkpoint (at most
  ``--checkpoint-minutes`` plus one step is the promise);
- ``--resume --steps <checkpoint step + 3>`` continues it with a log of unique, consecutive steps;
- a run killed before its first checkpoint does not block a plain re-run.

    .venv/bin/python bench/kill_resume.py --trials 20 --minutes 2 --checkpoint-minutes 0.25

Writes ``bench/results/kill_resume.json`` (with the CPU it ran on).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from geometry.errors import InputError  # noqa: E402
from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.run import load_checkpoint, read_log  # noqa: E402

TRAIN = ["--model", "fast", "--preset", "small", "--batch-rays", "1024", "--quiet"]


def vidnerf(*args: str) -> list[str]:
    return [sys.executable, "-m", "cli.main", *args]


def trial(scene: Path, run: Path, kill_at: float, minutes: float, checkpoint_minutes: float) -> dict:
    process = subprocess.Popen(vidnerf("train", "--data", str(scene), "--out", str(run), "--max-minutes", str(minutes),
                                       "--checkpoint-minutes", str(checkpoint_minutes), "--log-every", "1", *TRAIN),
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(kill_at)
    process.send_signal(signal.SIGKILL)
    process.wait()
    log = read_log(run)
    record = {"kill_at_s": round(kill_at, 2), "logged_steps": len(log),
              "last_logged_seconds": log[-1]["seconds"] if log else 0.0}
    checkpoint = run / "checkpoint.pt"
    if checkpoint.exists():
        try:
            state = load_checkpoint(run, __import__("torch").device("cpu"))
            record.update(checkpoint_step=int(state["step"]), checkpoint_seconds=round(float(state["seconds"]), 3),
                          corrupt=False)
        except InputError as error:
            record.update(corrupt=True, error=str(error))
            return record
    else:
        record.update(checkpoint_step=0, checkpoint_seconds=0.0, corrupt=False)
    record["lost_seconds"] = round(max(0.0, record["last_logged_seconds"] - record["checkpoint_seconds"]), 3)
    leftovers = [p.name for p in run.iterdir() if p.name.endswith((".tmp", ".partial"))] if run.exists() else []
    record["temporaries_left_by_the_kill"] = leftovers
    if record["checkpoint_step"]:
        target = record["checkpoint_step"] + 3
        done = subprocess.run(vidnerf("train", "--out", str(run), "--resume", "--steps", str(target), "--quiet"),
                              cwd=ROOT, capture_output=True, text=True)
        steps = [line["step"] for line in read_log(run)]
        record.update(resume_exit=done.returncode, resume_stderr=done.stderr.strip()[-300:],
                      log_is_consecutive=steps == list(range(1, target + 1)),
                      temporaries_after_resume=[p.name for p in run.iterdir() if p.name.endswith(".tmp")])
    elif run.exists():  # killed before its first checkpoint: a plain re-run must not be blocked
        done = subprocess.run(vidnerf("train", "--data", str(scene), "--out", str(run), "--steps", "2", *TRAIN),
                              cwd=ROOT, capture_output=True, text=True)
        record.update(rerun_exit=done.returncode, rerun_stderr=done.stderr.strip()[-300:])
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--checkpoint-minutes", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=ROOT / "runs" / "kill_resume")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "kill_resume.json")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    if args.work.exists():
        shutil.rmtree(args.work)  # this script's own scratch folder
    scene = args.work / "scene"
    make_synthetic_dataset(SyntheticConfig(num_frames=24, width=64, height=48, dynamic=False), scene,
                           show_progress=False)
    trials = []
    for i in range(args.trials):
        kill_at = rng.uniform(0.0, 60 * args.minutes)
        record = trial(scene, args.work / f"run_{i:02d}", kill_at, args.minutes, args.checkpoint_minutes)
        trials.append(record)
        print(json.dumps(record), flush=True)
        shutil.rmtree(args.work / f"run_{i:02d}", ignore_errors=True)
    resumed = [t for t in trials if t.get("checkpoint_step")]
    summary = {
        "trials": len(trials), "corrupt_checkpoints": sum(t["corrupt"] for t in trials),
        "killed_before_first_checkpoint": sum(not t.get("checkpoint_step") for t in trials),
        "max_lost_seconds": max((t.get("lost_seconds", 0.0) for t in trials), default=0.0),
        "promise_seconds": 60 * args.checkpoint_minutes,
        "resumed_ok": sum(t.get("resume_exit") == 0 and t.get("log_is_consecutive") for t in resumed),
        "resumed": len(resumed),
        "reruns_ok": sum(t.get("rerun_exit") == 0 for t in trials if "rerun_exit" in t),
        "reruns": sum("rerun_exit" in t for t in trials),
    }
    atomic_write_json(args.out, {"command": " ".join(sys.argv), "cpu": cpu_record(), "summary": summary,
                                 "settings": vars(args) | {"work": str(args.work), "out": str(args.out)},
                                 "trials": trials})
    print(json.dumps(summary))
    os.sync()


if __name__ == "__main__":
    main()
