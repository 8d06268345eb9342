"""photoloc.cpu: the CPU feature probe (/proc/cpuinfo text, the PHOTOLOC_CPU_FEATURES override) and the choices
made from it (int8 format, the bf16 training warning)."""

from __future__ import annotations

import pytest

from photoloc.cpu import ENV, FLAGS, ONEDNN_ENV, cpu_features, emulated_bf16_warning, parse_cpuinfo
from photoloc.errors import ConfigError
from photoloc.export import NO_VNNI_INT8_FORMAT, choose_int8_format

EPYC = """processor	: 0
vendor_id	: AuthenticAMD
model name	: AMD EPYC 7B12
flags		: fpu vme de pse tsc msr sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi2 sha_ni
bugs		: sysret_ss_attrs

processor	: 1
model name	: AMD EPYC 7B12
flags		: fpu avx2 avx512f avx512_vnni
"""
SAPPHIRE = """processor	: 0
model name	: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz
flags		: fpu avx2 avx512f avx512dq avx512_bf16 avx512_vnni avx_vnni amx_bf16 amx_tile amx_int8 avx512_fp16
"""


def test_parse_cpuinfo_reads_the_first_cpu_and_keeps_the_relevant_flags():
    model, flags = parse_cpuinfo(EPYC)
    assert model == "AMD EPYC 7B12" and flags == {"avx2"}  # the second CPU's flags are not mixed in
    model, flags = parse_cpuinfo(SAPPHIRE)
    assert model.startswith("Intel(R) Xeon(R) Platinum 8481C") and "avx512_fp16" not in flags
    assert flags == set(FLAGS)
    assert parse_cpuinfo("processor : 0\n") == (None, frozenset())


def test_cpu_features_from_a_file_and_the_override(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    epyc, spr = tmp_path / "epyc", tmp_path / "spr"
    epyc.write_text(EPYC)
    spr.write_text(SAPPHIRE)
    amd = cpu_features(epyc)
    assert (amd.model, amd.vnni, amd.native_bf16, amd.source) == ("AMD EPYC 7B12", False, False, str(epyc))
    assert amd.describe() == {"cpu": "AMD EPYC 7B12", "isa": ["avx2"], "vnni": False, "native_bf16": False,
                              "source": str(epyc)}
    intel = cpu_features(spr)
    assert intel.vnni and intel.native_bf16
    assert choose_int8_format(amd) == NO_VNNI_INT8_FORMAT and choose_int8_format(intel) == "u8s8"
    # the override replaces the flags (the model name stays)
    monkeypatch.setenv(ENV, "avx2, AVX512F")
    forced = cpu_features(spr)
    assert forced.flags == {"avx2", "avx512f"} and not forced.vnni and forced.source == ENV
    assert forced.model == intel.model and choose_int8_format() == NO_VNNI_INT8_FORMAT
    monkeypatch.setenv(ENV, "none")
    assert cpu_features(spr).flags == frozenset()
    monkeypatch.setenv(ENV, "avx2,amx_int8")
    assert cpu_features(epyc).vnni and choose_int8_format() == "u8s8"
    monkeypatch.setenv(ENV, "avx2,sse9")
    with pytest.raises(ConfigError, match=f"{ENV}=.*unknown flag.*sse9"):
        cpu_features(epyc)


def test_cpu_features_of_this_machine_without_cpuinfo(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    found = cpu_features(tmp_path / "no-cpuinfo")  # other systems: torch's pytorch/cpuinfo
    assert found.source == "torch.cpu" and found.flags <= set(FLAGS) and found.model


def test_bf16_warning_only_without_native_bf16(tmp_path, monkeypatch):
    spr = tmp_path / "spr"
    spr.write_text(SAPPHIRE)
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.delenv(ONEDNN_ENV, raising=False)
    assert emulated_bf16_warning(cpu_features(spr)) is None
    monkeypatch.setenv(ENV, "avx2,avx512f,avx512_vnni")  # VNNI without BF16: Cascade Lake
    note = emulated_bf16_warning()
    assert "runtime.bf16=true on a CPU without native bf16" in note and "leave runtime.bf16=false" in note


def test_onednn_capped_below_its_bf16_kernels_is_not_native_bf16(tmp_path, monkeypatch):
    """ONEDNN_MAX_CPU_ISA=AVX2 on a bf16 CPU (an AVX2-only CPU rehearsed): torch's bf16 is emulated there (a paper
    training step 13.6x slower than fp32, measured), so the features say so and the warning quotes the AVX2 figure;
    a cap that keeps the bf16 kernels changes nothing."""
    spr = tmp_path / "spr"
    spr.write_text(SAPPHIRE)
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setenv(ONEDNN_ENV, "avx2")
    capped = cpu_features(spr)
    assert not capped.native_bf16 and capped.vnni and "avx512f" in capped.flags  # ONNX Runtime's int8 ignores it
    assert capped.source.endswith("ONEDNN_MAX_CPU_ISA=AVX2: no bf16 kernels")
    note = emulated_bf16_warning(capped)
    assert "ONEDNN_MAX_CPU_ISA=AVX2 leaves oneDNN no bf16 kernels" in note and "13.60x for the paper preset" in note
    monkeypatch.setenv(ONEDNN_ENV, "AVX512_CORE_AMX")
    assert cpu_features(spr).native_bf16 and emulated_bf16_warning(cpu_features(spr)) is None
    monkeypatch.delenv(ONEDNN_ENV)
    monkeypatch.setenv(ENV, "avx2")  # an AVX2-only CPU, no cap: the AVX2 figure too
    assert "13.60x for the paper preset" in emulated_bf16_warning()
    monkeypatch.setenv(ENV, "avx2,avx512f")  # AVX-512 without bf16: the Xeon's figure
    assert "1.67x for the paper preset" in emulated_bf16_warning()
