"""The CPU a benchmark ran on, for its tables: these machines differ between sessions (AVX2-only on some, AMX on
others), so timings compare only within one CPU model and run."""
import platform

# The instruction-set extensions that decide which libtorch / oneDNN kernels run.
ISA = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu():
    """(model name, the ISA extensions of ISA it has)."""
    fallback = platform.processor() or platform.machine()
    try:
        lines = open("/proc/cpuinfo").read().splitlines()
    except OSError:
        return fallback, []
    field = lambda key: next((l.split(":", 1)[1] for l in lines if l.startswith(key)), None)  # noqa: E731
    name = (field("model name") or fallback).strip()
    flags = (field("flags") or "").split()
    return name, [f for f in ISA if f in flags]


def cpu_label():
    """"AMD EPYC (avx2, fma)"."""
    name, isa = cpu()
    return f"{name} ({', '.join(isa)})" if isa else name
