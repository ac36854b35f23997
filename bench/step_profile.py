"""Benchmark: where an occupancy model's training step spends its time -> bench/results/step_profile_<model>_<scene>.json.

Trains ``--warmup`` steps (so the occupancy grid has pruned empty space, as it has for most of a run), then times
``--steps`` more, split into phases: drawing the batch, the grid refresh (every ``update_every`` steps, so its
time is averaged over them), the march (the ray-box walk and grid lookups), the density without gradients (the
march's early-stopping pass and the refresh's probes), the field with gradients and the compositing, the
regularisers, the backward pass, and Adam.
It also counts the samples marched (the density pass) and kept (the field with gradients) per step: a step's
budget (``target_samples``) bounds only the kept ones. With ``--ops N`` it then trains as many steps again under
``torch.profiler`` and records the N operators with the most self time per step (the profiler's own overhead is
in these, not in the phases). Nothing else should run meanwhile.

    .venv/bin/python bench/step_profile.py --scene standup --warmup 150 --steps 32
    .venv/bin/python bench/step_profile.py --resume runs/bench_dynamic/fastdyn_standup --warmup 4 --steps 32 --tag late
    .venv/bin/python bench/step_profile.py --resume runs/bench_dynamic/fastdyn_standup --warmup 4 --steps 32 --ops 15
    .venv/bin/python bench/step_profile.py --resume runs/bench_dynamic/fastdyn_standup --overrides '{"precision": "bf16"}'
    .venv/bin/python bench/step_profile.py --resume runs/bench_dynamic/fastdyn_standup --march tensor --tag tensor
    .venv/bin/python bench/step_profile.py --resume runs/bench_dynamic/fastdyn_standup --encoding lookup --tag lookup
    .venv/bin/python bench/step_profile.py --resume runs/bench_dynamic/fastdyn_standup --slack -1 --tag no-predict
    .venv/bin/python bench/step_profile.py --scene jumpingjacks --warmup 300 --steps 32 --passes torch --tag torch
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import fields, replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models import fused  # noqa: E402
from models.fast import set_compiled_passes  # noqa: E402
from models.registry import model_spec  # noqa: E402
from pipeline.distributed import TrainSync  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.run import load_checkpoint  # noqa: E402
from pipeline.train_config import TrainConfig, read_run_config, run_dataset  # noqa: E402
from pipeline.train_loop import init_state, train_step, training_batch  # noqa: E402

DNERF = ROOT / ".." / "shared" / "data" / "dnerf"


class PhaseTimer:
    """Self time per phase: a phase timed inside another (the density pass inside the march) is left out of it."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._children: list[float] = []  # per open phase, the time its nested phases took

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        self._children.append(0.0)
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.seconds[name] += elapsed - self._children.pop()
            if self._children:
                self._children[-1] += elapsed

    def wrap(self, owner, method: str, name: str) -> None:
        """Time every call of ``owner.method`` under ``name`` (and leave it out of the enclosing phase)."""
        original = getattr(owner, method)

        def timed(*args, **kwargs):
            with self(name):
                return original(*args, **kwargs)

        setattr(owner, method, timed)


def top_operators(state, config: TrainConfig, dataset, device: torch.device, steps: int, count: int) -> dict:
    """Self CPU milliseconds per step of the ``count`` costliest operators over ``steps`` more training steps."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        for _ in range(steps):
            train_step(state, config, dataset, device)
            state.step += 1
    rows = sorted(profiler.key_averages(), key=lambda row: row.self_cpu_time_total, reverse=True)[:count]
    return {row.key: {"ms": round(row.self_cpu_time_total / 1000 / steps, 1), "calls": row.count // steps}
            for row in rows}


def timed_steps(state, config: TrainConfig, dataset, steps: int) -> tuple[float, dict[str, float], dict[str, int]]:
    """Train ``steps`` steps timing each phase: (total seconds, seconds per phase, rays and samples counted)."""
    model, timer = state.model, PhaseTimer()
    timer.wrap(model, "march", "march")  # the walk and grid lookups; its density pass is timed apart
    timer.wrap(model.field, "density", "density_without_gradients")  # the march's pass and the grid refresh's probes
    if hasattr(model.field, "density_and_encoding"):  # the march's pass when it keeps the plane features
        timer.wrap(model.field, "density_and_encoding", "density_without_gradients")
    counts = defaultdict(int)
    start = time.perf_counter()
    for _ in range(steps):
        with timer("batch"):
            rays, target, background, _ = training_batch(state, config, dataset, TrainSync())
        with timer("grid_refresh"):
            model.before_step(state.step)
        with timer("forward"):  # the field with gradients and the compositing (the march is timed apart)
            out = model(rays, randomized=True, background=background)
        with timer("loss_and_regularizers"):
            loss = sum(model.losses(out, target).values())
        with timer("backward"):
            state.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with timer("adam"):
            state.optimizer.step()
        counts["rays"] += rays.shape[0]
        counts["kept_samples"] += int(out.samples_per_ray.sum())
        counts["marched_samples"] += int(out.marched_per_ray[0, 0] * rays.shape[0])
        per_ray = max(float(out.samples_per_ray.mean()), 1.0)
        state.batch_rays = int(min(max(config.target_samples / per_ray, 256), 8 * config.batch_rays))
        state.step += 1
    total = time.perf_counter() - start
    return total, dict(timer.seconds), counts


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="fastdyn")
    parser.add_argument("--scene", default="standup")
    parser.add_argument("--data", type=Path, default=None, help="a dataset folder instead of a D-NeRF --scene")
    parser.add_argument("--downscale", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--steps", type=int, default=48)
    parser.add_argument("--overrides", default="",
                        help="JSON model overrides (with --resume: over the run's saved settings)")
    parser.add_argument("--tag", default="", help="suffix of the result file")
    parser.add_argument("--resume", type=Path, default=None, metavar="RUN",
                        help="start from a training run's checkpoint (its config; the run is only read)")
    parser.add_argument("--march", choices=("kernel", "tensor"), default="kernel",
                        help="the compiled march where it runs (default) or the tensor one")
    parser.add_argument("--slack", type=int, default=None,
                        help="the kernel march's predict_slack (default the renderer's; -1: no predicted stops)")
    parser.add_argument("--round-samples", type=int, default=None,
                        help="samples a ray keeps a kernel round before its density is looked at (default the "
                             "renderer's)")
    parser.add_argument("--encoding", choices=("reuse", "lookup"), default="reuse",
                        help="the pass with gradients takes the density pass's plane features (default) or looks "
                             "the planes up again")
    parser.add_argument("--passes", choices=("compiled", "torch"), default="compiled",
                        help="a fast field's passes without gradients: the compiled kernels (models.fused.plane_mlp, "
                             "the default) or torch's ops")
    parser.add_argument("--ops", type=int, default=0, metavar="N",
                        help="also profile as many steps again and record the N operators with most self time")
    return parser.parse_args()


def profiled_config(args: argparse.Namespace) -> tuple[TrainConfig, str, str]:
    """The training config to profile, its model and its scene: a run's own (``--resume``: a late training
    state, the grid pruned and rays with few samples each; ``--overrides`` then change field settings that leave
    the weights' shapes alone) or a fresh one of ``--model`` on ``--data`` or the D-NeRF ``--scene``."""
    overrides = json.loads(args.overrides) if args.overrides else {}
    if args.resume is not None:
        config = read_run_config(args.resume)
        if overrides:  # field settings into the saved field, the others (sampler, losses) beside it
            saved = config.model_saved or {}
            field_keys = {f.name for f in fields(model_spec(config.model).field_config)}
            field = {k: v for k, v in overrides.items() if k in field_keys}
            others = {k: v for k, v in overrides.items() if k not in field_keys}
            config = replace(config, model_overrides=overrides,
                             model_saved={**saved, **others, "field": {**saved.get("field", {}), **field}})
        return config, config.model, Path(config.data).name
    data = args.data if args.data is not None else DNERF / args.scene
    config = TrainConfig(data=str(data), model=args.model, steps=10**6, downscale=args.downscale,
                         model_overrides=overrides).with_preset_defaults()
    return config, args.model, Path(data).name


def main() -> None:
    args = parse_args()
    config, model_name, scene = profiled_config(args)
    device = torch.device("cpu")
    dataset = run_dataset(config)
    saved = None if args.resume is None else load_checkpoint(args.resume, device)
    state = init_state(config, dataset, device, saved, args.resume)
    state.model.use_kernel = args.march == "kernel"
    state.model.reuse_encoding = args.encoding == "reuse"
    set_compiled_passes(state.model, args.passes == "compiled")
    if args.round_samples is not None:
        state.model.round_samples = args.round_samples
    if args.slack is not None:
        state.model.predict_slack = None if args.slack < 0 else args.slack
    start_step = state.step
    start = time.perf_counter()
    for _ in range(args.warmup):
        train_step(state, config, dataset, device)
        state.step += 1
    warmup_seconds = time.perf_counter() - start
    total, seconds, counts = timed_steps(state, config, dataset, args.steps)
    model = state.model
    operators = top_operators(state, config, dataset, device, args.steps, args.ops) if args.ops else None
    result = {
        "cpu": cpu_record(), "model": model_name, "scene": scene, "overrides": config.model_overrides,
        "resumed_from": None if args.resume is None else str(args.resume), "start_step": start_step,
        "warmup_steps": args.warmup, "warmup_seconds": round(warmup_seconds, 1), "steps": args.steps,
        "ms_per_step": round(1000 * total / args.steps, 1),
        "ms_per_step_by_phase": {k: round(1000 * v / args.steps, 1) for k, v in seconds.items()},
        "per_step": {k: v // args.steps for k, v in counts.items()},
        "parameters": sum(p.numel() for p in model.parameters()),
        "occupied_fraction": model.grid.occupied_fraction(),
        **({"operators_self_ms_per_step": operators} if operators else {}),
        "torch": torch.__version__, "threads": torch.get_num_threads(),
        "plane_kernel": fused.kernel_name(),
        "march": "kernel" if state.model.use_kernel and fused.march_usable(model.grid.aabb) else "tensor",
        "encoding": args.encoding,
        "passes": args.passes,
        "predict_slack": state.model.predict_slack,
        "round_samples": state.model.round_samples,
    }
    out = ROOT / "bench" / "results" / f"step_profile_{model_name}_{scene}{'_' + args.tag if args.tag else ''}.json"
    atomic_write_json(out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
