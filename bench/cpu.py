"""The CPU a benchmark ran on, for its record (``models.hardware.cpu_record``: model name, cores, the
instruction-set flags that change torch's and the fused kernel's speed: AVX2, AVX-512, bf16, AMX)."""

from models.hardware import FLAGS_THAT_MATTER, cpu_record

__all__ = ["FLAGS_THAT_MATTER", "cpu_record"]
