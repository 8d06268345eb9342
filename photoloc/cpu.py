"""The CPU features that decide which reduced-precision kernels are fast and exact on this machine.

`cpu_features()` reads the first CPU's ``model name`` and ``flags`` from /proc/cpuinfo (Linux; the kernel's own
list, no library needed), else asks torch's bundled pytorch/cpuinfo (``torch.cpu._is_*_supported``, other
systems). Only the flags of `FLAGS` are kept:

- ``avx2``, ``avx512f``: the vector width of the fp32 and int8 kernels.
- ``avx512_vnni``, ``avx_vnni`` (and ``amx_int8``): int8 dot products without intermediate 16-bit sums. Without
  them ONNX Runtime's U8S8 kernels (VPMADDUBSW) can saturate: int8 poses then drift by degrees (see
  photoloc.export.choose_int8_format).
- ``avx512_bf16``, ``amx_bf16`` (+ ``amx_tile``): native bfloat16; elsewhere bf16 is emulated and slower than fp32.

``PHOTOLOC_CPU_FEATURES`` (comma-separated names of `FLAGS`, or ``none``) replaces the detected flags, e.g.
``PHOTOLOC_CPU_FEATURES=avx2`` forces the path of an AVX2-only CPU (tests, or to rehearse another machine).
``ONEDNN_MAX_CPU_ISA`` below oneDNN's bf16 ISAs (e.g. ``AVX2``) removes the bf16 flags: torch's oneDNN then has no
bf16 kernels, whatever the CPU has.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from photoloc.errors import ConfigError

__all__ = ["FLAGS", "ENV", "ONEDNN_ENV", "CpuFeatures", "cpu_features", "parse_cpuinfo", "emulated_bf16_warning",
           "one_blas_thread"]

FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")
ENV = "PHOTOLOC_CPU_FEATURES"
ONEDNN_ENV = "ONEDNN_MAX_CPU_ISA"
#: the ONEDNN_MAX_CPU_ISA values that keep oneDNN's bf16 kernels (oneDNN's ISA names; others, AVX2 or AVX512_CORE_VNNI,
#: are below them)
_ONEDNN_BF16_ISAS = {"ALL", "AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16",
                     "AVX10_1_512", "AVX10_1_512_AMX", "AVX10_1_512_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2"}
_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})
_CAPPED = "no bf16 kernels"  # the end of CpuFeatures.source when ONEDNN_MAX_CPU_ISA removed the bf16 flags
_TORCH_PROBES = {"avx2": "_is_avx2_supported", "avx512f": "_is_avx512_supported", "avx512_vnni": "_is_vnni_supported",
                 "avx512_bf16": "_is_avx512_bf16_supported", "amx_tile": "_is_amx_tile_supported"}


@dataclass(frozen=True)
class CpuFeatures:
    """model: the CPU's name; flags: the present names of FLAGS; source: where they were read."""

    model: str
    flags: frozenset[str]
    source: str

    @property
    def vnni(self) -> bool:
        """int8 dot products without saturation (AVX512-VNNI, AVX-VNNI or AMX-INT8)."""
        return bool(self.flags & {"avx512_vnni", "avx_vnni", "amx_int8"})

    @property
    def native_bf16(self) -> bool:
        """bfloat16 arithmetic in hardware (AVX512-BF16 or AMX-BF16)."""
        return bool(self.flags & {"avx512_bf16", "amx_bf16"})

    def describe(self) -> dict:
        """JSON-able: {"cpu", "isa" (FLAGS present, in FLAGS order), "vnni", "native_bf16", "source"}."""
        return {"cpu": self.model, "isa": [f for f in FLAGS if f in self.flags], "vnni": self.vnni,
                "native_bf16": self.native_bf16, "source": self.source}


def parse_cpuinfo(text: str) -> tuple[str | None, frozenset[str]]:
    """/proc/cpuinfo text -> (the first CPU's model name or None, its flags among FLAGS)."""
    model, flags = None, None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and flags is None:
            flags = frozenset(value.split()) & frozenset(FLAGS)
    return model, flags if flags is not None else frozenset()


@lru_cache(maxsize=1)
def _detected(path: str) -> CpuFeatures:
    import platform

    try:
        model, flags = parse_cpuinfo(Path(path).read_text())
        return CpuFeatures(model or platform.processor() or "unknown", flags, path)
    except OSError:
        pass
    import torch.cpu

    found = frozenset(f for f, probe in _TORCH_PROBES.items() if getattr(torch.cpu, probe, lambda: False)())
    if "amx_tile" in found:  # torch probes the tile unit; AMX CPUs (Sapphire Rapids on) all have AMX-BF16/INT8
        found |= {"amx_bf16", "amx_int8"}
    return CpuFeatures(platform.processor() or platform.machine() or "unknown", found, "torch.cpu")


def _onednn_cap() -> str:
    """ONEDNN_MAX_CPU_ISA as oneDNN reads it (upper case; "" when unset)."""
    return os.environ.get(ONEDNN_ENV, "").strip().upper()


def cpu_features(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> CpuFeatures:
    """This machine's CpuFeatures; PHOTOLOC_CPU_FEATURES (read on every call) replaces the flags, and
    ONEDNN_MAX_CPU_ISA below oneDNN's bf16 ISAs removes avx512_bf16 / amx_bf16 (torch's kernels cannot use them)."""
    features = _detected(str(cpuinfo))
    override = os.environ.get(ENV)
    if override is not None:
        names = {n.strip().lower() for n in override.split(",") if n.strip()} - {"none"}
        unknown = sorted(names - set(FLAGS))
        if unknown:
            raise ConfigError(f"{ENV}={override!r}: unknown flag(s) {', '.join(unknown)}; use a comma-separated "
                              f"subset of {', '.join(FLAGS)}, or 'none'")
        features = CpuFeatures(features.model, frozenset(names), ENV)
    cap = _onednn_cap()
    if cap and cap not in _ONEDNN_BF16_ISAS and features.flags & _BF16_FLAGS:
        features = CpuFeatures(features.model, features.flags - _BF16_FLAGS,
                               f"{features.source}, {ONEDNN_ENV}={cap}: {_CAPPED}")
    return features


#: time of a training step's network (forward + backward) with bf16 autocast / fp32 without native bf16
#: (benchmarks/results/bf16_emulated.md: an Intel Xeon with AVX-512 but no AVX512-BF16 / AMX, 2 cores): {preset: ratio}
EMULATED_BF16_SLOWDOWN = {"paper": 1.67, "cpu": 1.37}
#: the same for a whole training step where oneDNN runs AVX2 kernels (an AVX2-only CPU; measured as one on an AVX-512
#: EPYC with ONEDNN_MAX_CPU_ISA=AVX2, benchmarks/results/training_avx2_capped.md: "ours" vs "ours - bf16")
EMULATED_BF16_SLOWDOWN_AVX2 = {"paper": 13.6, "cpu": 12.9}


def emulated_bf16_warning(features: CpuFeatures | None = None) -> str | None:
    """The warning for runtime.bf16=true on this CPU, or None where bf16 is native (AMX / AVX512-BF16)."""
    features = features or cpu_features()
    if features.native_bf16:
        return None
    cap = _onednn_cap()
    avx2 = "avx512f" not in features.flags or (cap and not cap.startswith(("AVX512", "AVX10", "ALL")))
    table, what = ((EMULATED_BF16_SLOWDOWN_AVX2, "a training step measured {} where oneDNN runs AVX2 kernels, "
                    "benchmarks/results/training_avx2_capped.md") if avx2 else
                   (EMULATED_BF16_SLOWDOWN, "a step's network measured {} on an AVX-512 CPU without bf16, "
                    "benchmarks/results/bf16_emulated.md"))
    measured = what.format(", ".join(f"{ratio:.2f}x for the {preset} preset" for preset, ratio in table.items()))
    why = (f"{ONEDNN_ENV}={cap} leaves oneDNN {_CAPPED}" if cap and features.source.endswith(_CAPPED)
           else "no amx_bf16 / avx512_bf16")
    return (f"runtime.bf16=true on a CPU without native bf16 ({features.model}: {why}): bf16 autocast is emulated "
            f"here and slower than fp32 ({measured}); leave runtime.bf16=false on this machine")


@lru_cache(maxsize=1)
def one_blas_thread() -> int:
    """Numpy's OpenBLAS to one thread, for the rest of the process (threadpoolctl; torch's threads untouched) ->
    the OpenBLAS libraries limited. Called where photoloc starts its own second thread (the localizer's SIFT, the
    tracker's anchor): that thread takes the other core, and OpenBLAS's idle threads spin on the cores after each
    product, stalling the stream's thread (a flow frame waited ~8 ms for its core beside the anchor on 2 cores;
    none with one BLAS thread: benchmarks/results/blas_threads.md)."""
    from threadpoolctl import ThreadpoolController

    chosen = ThreadpoolController().select(internal_api="openblas")
    chosen.limit(limits=1)
    return len(chosen.lib_controllers)
