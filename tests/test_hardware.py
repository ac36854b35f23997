"""Run-time hardware choices (models.hardware): bf16 only where it is native, the CPU named in records."""

from __future__ import annotations

import pytest

from models import hardware
from models.hardware import choose_precision, cpu_record, native_bf16

AVX2_ONLY = {"avx2", "fma", "f16c", "sse4_2"}  # e.g. an AMD EPYC (Zen 2/3) or an Intel Haswell-Skylake client
SAPPHIRE_RAPIDS = AVX2_ONLY | {"avx512f", "avx512_bf16", "amx_tile", "amx_bf16"}
ARM_BF16 = {"fp", "asimd", "bf16"}  # aarch64 with FEAT_BF16 (Graviton 3, Apple M2 under Linux)


@pytest.mark.parametrize("flags, native", [(AVX2_ONLY, False), (SAPPHIRE_RAPIDS, True), (ARM_BF16, True),
                                           (AVX2_ONLY | {"avx512f", "avx512_vnni"}, False), (set(), False)])
def test_native_bf16_only_with_the_flags_that_make_it_native(flags, native):
    assert native_bf16("cpu", flags) is native
    precision, reason = choose_precision("auto", "cpu", flags)
    assert precision == ("bf16" if native else "fp32")
    assert reason.startswith("auto:") and ("has native bf16" in reason) is native


def test_an_explicit_precision_is_kept_and_an_emulated_bf16_is_named():
    assert choose_precision("fp32", "cpu", SAPPHIRE_RAPIDS)[0] == "fp32"
    precision, reason = choose_precision("bf16", "cpu", AVX2_ONLY)
    assert precision == "bf16" and "emulated" in reason
    assert "emulated" not in choose_precision("bf16", "cpu", SAPPHIRE_RAPIDS)[1]


def test_the_flags_come_from_cpuinfo(monkeypatch):
    monkeypatch.setattr(hardware, "cpu_fields", lambda: {"model name": "Test CPU", "flags": "avx2 amx_bf16 fma"})
    assert native_bf16("cpu") and choose_precision("auto")[0] == "bf16"
    record = cpu_record()
    assert record["model"] == "Test CPU" and record["flags"] == ["avx2", "fma", "amx_bf16"]
    monkeypatch.setattr(hardware, "cpu_fields", lambda: {})  # no /proc/cpuinfo (macOS, Windows): fp32
    assert choose_precision("auto")[0] == "fp32"
