"""The machine a benchmark ran on, for the first line of its output: figures compare only within one machine."""

import os


def machine() -> str:
    """The CPU model, its cores, and the instructions bf16 speed depends on (Linux's /proc/cpuinfo)."""
    try:
        info = open("/proc/cpuinfo").read()
    except OSError:
        return f"{os.cpu_count()} CPUs"
    model = info.split("model name")[1].split(":", 1)[1].splitlines()[0].strip()
    flags = set(info.split("flags")[1].split(":", 1)[1].splitlines()[0].split())
    extra = [name for flag, name in (("avx512_bf16", "AVX-512 BF16"), ("amx_bf16", "AMX")) if flag in flags]
    return f"{model}, {os.cpu_count()} CPUs, {', '.join(extra) or 'no AVX-512 BF16, no AMX'}"
