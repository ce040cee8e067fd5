"""What machine a benchmark ran on: timings from different CPUs are not comparable.

The same shipped model's predict graph took 58-65 ms per keyframe in `bench pipeline` on the
machines of 2026-12-14/15 and 117 ms on the AMD EPYC (AVX2, no AVX-512, no VNNI) of 2026-12-17,
where the int8 graph took 0.96-1.07x the fp32 one's time (0.79x on the earlier machines). So
every benchmark prints this line and stores it in its JSON; the instruction-set extensions
listed are those that onnxruntime's fp32 and int8 kernels are specialised for.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

# instruction-set extensions that decide int8 and fp32 kernel speed, as /proc/cpuinfo names them
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8",   # x86
             "asimd", "asimddp", "i8mm", "sve")                                   # ARM


def _cpuinfo(path: Path = Path("/proc/cpuinfo")) -> tuple[str, set]:
    """(model name, flags) from a Linux cpuinfo file; ('', set()) where there is none."""
    try:
        text = path.read_text()
    except OSError:
        return "", set()
    name, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and not name:
            name = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return name, flags


def machine_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """{"cpu", "cores", "isa" (the ISA_FLAGS present), "int8_dot_product" (VNNI or ARM dot
    product present), "load_1min", "onnxruntime", "machine"}."""
    name, flags = _cpuinfo(cpuinfo)
    isa = [f for f in ISA_FLAGS if f in flags]
    try:
        import onnxruntime
        ort_version = onnxruntime.__version__
    except ImportError:
        ort_version = None
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {"cpu": name or platform.processor() or "unknown", "cores": os.cpu_count(), "isa": isa,
            "int8_dot_product": any(f in flags for f in ("avx512_vnni", "avx_vnni", "amx_int8", "asimddp")),
            "load_1min": load, "onnxruntime": ort_version, "machine": platform.machine()}


def format_machine(info: dict) -> str:
    """One line for a benchmark's printout."""
    return (f"machine: {info['cpu']}, {info['cores']} cores, {' '.join(info['isa']) or 'no listed ISA extensions'}"
            f" (int8 dot product: {'yes' if info['int8_dot_product'] else 'no'}), load {info['load_1min']}, "
            f"onnxruntime {info['onnxruntime']}")
