"""How much of Adam's step its eps leaves each parameter of a trained run -> JSON (default next to the run's
checkpoint, ``adam_update_share.json``; ``--out`` elsewhere).

Adam moves a parameter by ``lr * m_hat / (sqrt(v_hat) + eps)``. Where a gradient's scale ``sqrt(v_hat)`` is near
``eps`` or below it, eps shrinks the step by ``sqrt(v_hat) / (sqrt(v_hat) + eps)``: this script reads the
second moments from the run's saved optimiser state and reports, for each parameter tensor, the quantiles of
``sqrt(v_hat)``, the fraction of its entries that ever had a gradient, and the mean of that share over them at
each ``--eps`` (torch's default 1e-8, instant-ngp's 1e-15). A share near 1 means eps changes nothing there; a
share of 0.1 means the tensor learns at a tenth of the rate the schedule names.

    .venv/bin/python bench/adam_update_share.py runs/bench_dynamic/fastdyn_jumpingjacks_val-s37-base \\
        --out bench/results/adam_update_share_fastdyn_jumpingjacks.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from models.registry import build_model  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.run import load_checkpoint  # noqa: E402
from pipeline.train_config import read_run_config  # noqa: E402

UNIT_BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def update_share(scale: torch.Tensor, eps: float) -> float:
    """Mean of ``sqrt(v_hat) / (sqrt(v_hat) + eps)`` over the entries that ever had a gradient (``scale > 0``;
    an entry no ray reached has no step to shrink): what eps leaves of Adam's step."""
    touched = scale[scale > 0]
    return float((touched / (touched + eps)).mean()) if touched.numel() else float("nan")


def shares(run: Path, eps_values: list[float]) -> dict:
    # the run's model built only for its parameters' names, in the order the optimiser was given them (the scene's
    # box changes no parameter, so the dataset is not read)
    parameters = list(build_model(read_run_config(run).model_config, UNIT_BOX).named_parameters())
    checkpoint = load_checkpoint(run, torch.device("cpu"))
    optimizer = checkpoint["optimizer"]
    group = optimizer["param_groups"][0]
    beta2 = group["betas"][1]
    if len(parameters) != len(group["params"]):
        raise SystemExit(f"error: the optimiser holds {len(group['params'])} tensors, the model {len(parameters)}")
    tensors = []
    for (name, parameter), index in zip(parameters, group["params"]):
        state = optimizer["state"].get(index)
        if state is None:
            continue
        if state["exp_avg_sq"].shape != parameter.shape:
            raise SystemExit(f"error: {name} is {tuple(parameter.shape)} in the model, "
                             f"{tuple(state['exp_avg_sq'].shape)} in the optimiser")
        step = float(state["step"])
        scale = (state["exp_avg_sq"].double() / (1 - beta2**step)).sqrt().flatten()
        sample = scale[torch.randperm(scale.numel(), generator=torch.Generator().manual_seed(0))[:1_000_000]]
        quantiles = torch.quantile(sample, torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)).tolist()
        tensors.append({"name": name, "shape": list(state["exp_avg_sq"].shape), "entries": scale.numel(),
                        "touched": round(float((scale > 0).double().mean()), 4),
                        "sqrt_v_hat_q10_q50_q90": [float(f"{q:.3e}") for q in quantiles],
                        "share": {f"{eps:g}": round(update_share(scale, eps), 4) for eps in eps_values}})
    return {"run": str(run), "step": int(checkpoint["step"]), "eps_trained": group["eps"],
            "betas": list(group["betas"]), "tensors": tensors}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--eps", type=float, nargs="+", default=[1e-8, 1e-10, 1e-12, 1e-15])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    record = {"cpu": cpu_record(), **shares(args.run, args.eps)}
    out = args.out or args.run / "adam_update_share.json"
    atomic_write_json(out, record)
    for tensor in record["tensors"]:
        print(f"{tensor['name']:40s} {str(tensor['shape']):18s} touched {tensor['touched']:.3f} "
              f"sqrt(v_hat) {tensor['sqrt_v_hat_q10_q50_q90']} share {tensor['share']}")


if __name__ == "__main__":
    main()
