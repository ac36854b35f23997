"""Benchmark (a probe): would averaging a run's last weights (an exponential moving average, EMA) score higher
than its final weights? -> bench/results/weight_average_<tag>.json.

Continues a finished run for ``--steps`` more steps at its final learning rate (its budget is spent), keeping an
EMA of the parameters for each ``--decays`` (the occupancy grid's buffers follow the run), and scores the split
(pooled PSNR, every ``--every``-th view) for the saved weights, the raw weights after the extra steps and each
EMA. If the final weights were dominated by the noise of the last steps, the EMA would beat the raw ones at the
same step; the saved-to-raw difference is what the extra steps alone give. Nothing else should run meanwhile.

    .venv/bin/python bench/weight_average.py --run runs/bench_lego_fast_10min_val-s26 --split val --every 4
    .venv/bin/python bench/weight_average.py --run runs/bench_dynamic/fastdyn_jumpingjacks_tune15-heldout-weighted-s25 \
        --split heldout_times --steps 200 --tag fastdyn_jumpingjacks
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from pipeline.distributed import TrainSync  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.loaded_run import load_run, render_view, time_of  # noqa: E402
from pipeline.metrics import mse, pooled_psnr  # noqa: E402
from pipeline.run import load_checkpoint  # noqa: E402
from pipeline.train_config import read_run_config  # noqa: E402
from pipeline.train_loop import init_state, train_step  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--split", default="val", help="the views scored (val or heldout_times: never test)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--decays", default="0.9,0.97")
    parser.add_argument("--tag", default="fast_lego")
    args = parser.parse_args()
    decays = [float(d) for d in args.decays.split(",")]
    device = torch.device("cpu")
    loaded = load_run(args.run, "cpu")
    views = loaded.dataset.split(args.split)

    def score(model: torch.nn.Module) -> float:
        """``model``'s pooled PSNR on the views, rendered as eval does (in eval mode, left in it)."""
        model.eval()
        scored, errors = dataclasses.replace(loaded, model=model), []
        with torch.no_grad():
            for i in range(0, len(views), args.every):
                out = render_view(scored, views.cameras, i, time_of(views, i))
                errors.append(mse(out.rgb, views.colors(i, loaded.dataset.background)))
        return round(pooled_psnr(errors), 4)

    config = read_run_config(args.run)
    state = init_state(config, loaded.dataset, device, load_checkpoint(args.run, device), args.run)
    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "split": args.split, "every": args.every, "step": state.step,
              "extra_steps": args.steps, "saved": score(state.model)}
    config = dataclasses.replace(config, steps=state.step + args.steps)  # progress stays 1: the final lr
    parameters = dict(state.model.named_parameters())
    averages = {d: {name: p.detach().clone() for name, p in parameters.items()} for d in decays}
    sync, start = TrainSync(), time.perf_counter()
    state.model.train()
    for _ in range(args.steps):
        train_step(state, config, loaded.dataset, device, sync)
        state.step += 1
        with torch.no_grad():
            for decay, average in averages.items():
                for name, value in average.items():
                    value.lerp_(parameters[name], 1 - decay)
    record["train_seconds"] = round(time.perf_counter() - start, 1)
    record["raw_after"] = score(state.model)
    for decay, average in averages.items():
        model = copy.deepcopy(state.model)
        with torch.no_grad():
            for name, p in model.named_parameters():
                p.copy_(average[name])
        record[f"ema_{decay:g}"] = score(model)
    atomic_write_json(ROOT / "bench" / "results" / f"weight_average_{args.tag}.json", record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
