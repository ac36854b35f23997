"""The CPU a benchmark ran on, for its record: model name, cores, and the instruction-set flags that change
torch's and the fused kernel's speed (AVX2, AVX-512, bf16, AMX)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

FLAGS_THAT_MATTER = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "f16c")


def cpu_record() -> dict:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model in ("", platform.machine(), platform.processor()):
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return {"model": model, "machine": platform.machine(), "cores": os.cpu_count(),
            "flags": [f for f in FLAGS_THAT_MATTER if f in flags]}
