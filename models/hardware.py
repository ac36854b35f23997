"""What the machine a run is on can do, and the choices that follow from it (precision), decided at run time:
a default tuned to one CPU is wrong on another (bf16 autocast is 2.5x faster than fp32 on a CPU with AVX-512
bf16 or AMX, and 6x slower on one with AVX2 only, where torch emulates it)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

CPU_FIELDS = ("model name", "flags", "Features", "CPU implementer", "CPU part")  # x86 and ARM names
FLAGS_THAT_MATTER = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "f16c", "bf16")
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")  # x86 AVX-512 BF16, AMX; ARM's FEAT_BF16 ("bf16")
PRECISIONS = ("auto", "fp32", "bf16")


def cpu_fields() -> dict[str, str]:
    """The first core's ``CPU_FIELDS`` from ``/proc/cpuinfo`` (flags sorted); empty where there is none."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in CPU_FIELDS and key not in fields:
            fields[key] = " ".join(sorted(value.split())) if key in ("flags", "Features") else value.strip()
    return fields


def cpu_flags(fields: dict[str, str] | None = None) -> set[str]:
    fields = cpu_fields() if fields is None else fields
    return set((fields.get("flags") or fields.get("Features", "")).split())


def cpu_record() -> dict:
    """The CPU for a record (benchmark, config.json): model, cores, the flags that change torch's speed, and
    torch's own reading of its vector capability."""
    fields = cpu_fields()
    flags = cpu_flags(fields)
    return {"model": fields.get("model name") or platform.processor() or platform.machine(),
            "machine": platform.machine(), "cores": os.cpu_count(),
            "flags": [f for f in FLAGS_THAT_MATTER if f in flags],
            "torch_capability": torch.backends.cpu.get_cpu_capability()}


def native_bf16(device: str = "cpu", flags: set[str] | None = None) -> bool:
    """Whether bfloat16 matmuls run natively (not emulated) on ``device``: on CUDA the GPU's own answer, on a
    CPU one of ``NATIVE_BF16_FLAGS`` in its flags (``/proc/cpuinfo``; elsewhere no flags, so no)."""
    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return bool((cpu_flags() if flags is None else flags) & set(NATIVE_BF16_FLAGS))


def choose_precision(requested: str, device: str = "cpu", flags: set[str] | None = None) -> tuple[str, str]:
    """``(precision, reason)``: ``auto`` is bf16 where the hardware has native bf16, else fp32; an explicit
    ``fp32``/``bf16`` is kept (with a reason that says whether it is native)."""
    native = native_bf16(device, flags)
    where = "the GPU" if device.startswith("cuda") else "this CPU"
    if requested == "auto":
        if native:
            return "bf16", f"auto: {where} has native bf16"
        return "fp32", f"auto: {where} has no native bf16 (it would be emulated, several times slower than fp32)"
    return requested, f"asked for{'' if requested == 'fp32' or native else ' (emulated on ' + where + ')'}"
