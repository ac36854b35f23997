"""The CPU a benchmark ran on, for its record: model name, cores, and the instruction-set flags that change
torch's and the fused kernel's speed (AVX2, AVX-512, bf16, AMX)."""

from __future__ import annotations

import os
import platform

from models.fused import cpu_fields

FLAGS_THAT_MATTER = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "f16c")


def cpu_record() -> dict:
    fields = cpu_fields()
    flags = set((fields.get("flags") or fields.get("Features", "")).split())
    return {"model": fields.get("model name") or platform.processor() or platform.machine(),
            "machine": platform.machine(), "cores": os.cpu_count(),
            "flags": [f for f in FLAGS_THAT_MATTER if f in flags]}
