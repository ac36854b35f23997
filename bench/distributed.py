"""Benchmark: one run spread over processes with torchrun, against one process on the same cores
-> bench/results/distributed.json.

On the shared lego (400x400, ``fast``): trains ``--minutes`` with 1 process x all cores and with ``--nproc``
processes x (cores / nproc) threads, each from scratch on the same seed; records training rays/s, steps and
the test PSNR of both (every ``--score-every``-th test view). Then evaluates the 200 test views of the one-process
run with 1 process and with ``--nproc`` processes (wall time of the whole command, start-up included, and
seconds per image; ``--eval-every K``: every K-th view), and checks that both evaluations wrote the same images
and PSNR.

    .venv/bin/python bench/distributed.py --minutes 3

Each measurement runs in a fresh process (the script itself, in ``--worker`` mode, under torchrun for several
processes), one after another with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LEGO = ROOT / ".." / "shared" / "data" / "nerf_synthetic" / "lego"


def worker(args: argparse.Namespace) -> None:
    """One measurement, in this process (one of torchrun's, or alone); rank 0 writes its result to ``--result``."""
    import torch

    from pipeline.evaluate import evaluate
    from pipeline.io import atomic_write_json
    from pipeline.train import TrainConfig, train

    rank = int(os.environ.get("RANK", "0"))
    if args.worker == "train":
        config = TrainConfig(data=str(args.data), model="fast", steps=10**7, max_minutes=args.minutes, seed=0)
        result = train(config, args.run, overwrite=True, show_progress=False)
        scored = evaluate(args.run, "test", every=args.score_every, show_progress=False)  # every rank takes part
        if rank == 0:
            result.update(test_psnr=scored["psnr"], test_psnr_pooled=scored["psnr_pooled"],
                          test_images=scored["num_images"])
    else:
        metrics = evaluate(args.run, "test", every=args.eval_every, show_progress=False)
        result = {k: metrics[k] for k in ("psnr", "psnr_pooled", "num_images", "seconds_per_image")} if metrics else {}
        if metrics:
            folder = Path(args.run) / "eval" / "test"
            digest = hashlib.sha256()
            for path in sorted(folder.glob("*.png")):
                digest.update(path.name.encode() + path.read_bytes())
            result["images_sha256"] = digest.hexdigest()
    if rank == 0:
        atomic_write_json(args.result, {**result, "threads": torch.get_num_threads(),
                                        "world_size": int(os.environ.get("WORLD_SIZE", "1"))})


def measure(kind: str, processes: int, run: Path, args: argparse.Namespace) -> dict:
    """Run one ``--worker kind`` measurement in ``processes`` fresh processes; its result and wall seconds."""
    result = ROOT / "runs" / "bench_distributed" / f"{kind}_{processes}.json"
    result.parent.mkdir(parents=True, exist_ok=True)
    result.unlink(missing_ok=True)
    own = [str(Path(__file__).resolve()), "--worker", kind, "--run-folder", str(run), "--result", str(result),
           "--minutes", str(args.minutes), "--score-every", str(args.score_every), "--data", str(args.data),
           "--eval-every", str(args.eval_every)]
    if processes == 1:
        command = [sys.executable, *own]
    else:
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes),
                   *own]
    start = time.perf_counter()
    subprocess.run(command, check=True, cwd=ROOT)
    wall = time.perf_counter() - start
    return {**json.loads(result.read_text()), "processes": processes, "wall_seconds": round(wall, 1)}


def compare_evaluations(one: dict, many: dict) -> dict:
    """The written images byte for byte, and the PSNRs: each process renders in floats with its own thread count,
    so the metrics (computed before the 8-bit images are written) may differ in the last digits."""
    return {"images_identical": one["images_sha256"] == many["images_sha256"],
            "psnr_difference_db": abs(one["psnr"] - many["psnr"]),
            "psnr_pooled_difference_db": abs(one["psnr_pooled"] - many["psnr_pooled"])}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--minutes", type=float, default=3.0, help="training time of each run")
    parser.add_argument("--nproc", type=int, default=2)
    parser.add_argument("--score-every", type=int, default=8, help="the trained runs' PSNR: every K-th test view")
    parser.add_argument("--data", type=Path, default=LEGO)
    parser.add_argument("--eval-every", type=int, default=1, help="the timed evaluations: every K-th test view (1: 200)")
    parser.add_argument("--skip-eval", action="store_true", help="training only (no timed evaluations)")
    parser.add_argument("--worker", choices=["train", "eval"], default=None, help=argparse.SUPPRESS)
    # not --run: torchrun would take it for its own --run-path
    parser.add_argument("--run-folder", dest="run", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args)
    if not args.data.is_dir():
        raise SystemExit(f"no lego at {args.data}: give --data (the shared nerf_synthetic/lego)")

    import torch

    from bench.cpu import cpu_record
    from pipeline.io import atomic_write_json

    runs = ROOT / "runs" / "bench_distributed"
    one_run, many_run = runs / "one_process", runs / f"{args.nproc}_processes"
    training = [measure("train", 1, one_run, args), measure("train", args.nproc, many_run, args)]
    record = {"cpu": cpu_record(), "torch": torch.__version__, "cores": os.cpu_count(), "data": "nerf_synthetic/lego",
              "model": "fast", "train_minutes": args.minutes, "score_every": args.score_every,
              "eval_every": args.eval_every, "training": training}
    if not args.skip_eval:
        evaluation = [measure("eval", 1, one_run, args), measure("eval", args.nproc, one_run, args)]
        record["evaluation"] = evaluation
        record.update(compare_evaluations(*evaluation))
    out = ROOT / "bench" / "results" / "distributed.json"
    atomic_write_json(out, record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
