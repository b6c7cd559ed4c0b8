"""What a result ran on: the facts that decide which floating-point kernels a run used.

MuJoCo, numba and the BLAS library pick their kernels by the CPU they find (OpenBLAS names its
"coretype", for example Haswell on an AMD EPYC), and torch dispatches on its CPU capability
(AVX2, AVX512). One scripted demonstration that ends a step sooner on another machine re-rolls
every number after it, so each metrics file records :func:`host_info` beside its numbers
(``pipeline.outputs.write_metrics``) and a reader can see why two runs of one commit differ.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
from importlib.metadata import PackageNotFoundError, version
from typing import Any

# the CPU flags that change which SIMD kernels BLAS, oneDNN, MuJoCo and numba's LLVM choose
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
              "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile", "neon", "asimd", "sve")


def _cpuinfo() -> tuple[str, list[str]]:
    """(model name, flags) from /proc/cpuinfo; ("", []) where there is none (macOS, Windows)."""
    model, flags = "", []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "Hardware", "cpu model") and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = value.split()
                if model and flags:
                    break
    except OSError:
        pass
    return model or platform.processor(), flags


def _versions(*packages: str) -> dict[str, str]:
    out = {}
    for pkg in packages:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    return out


def _blas() -> list[dict[str, Any]]:
    """The BLAS/OpenMP libraries loaded in this process, as threadpoolctl reports them."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    keep = ("user_api", "internal_api", "prefix", "version", "architecture", "threading_layer", "num_threads")
    return [{k: lib.get(k) for k in keep if lib.get(k) is not None} for lib in threadpool_info()]


def _torch() -> dict[str, Any]:
    try:
        import torch
    except ImportError:
        return {}
    return {"version": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "num_threads": torch.get_num_threads()}


@functools.lru_cache(maxsize=1)
def _static() -> dict[str, Any]:
    model, flags = _cpuinfo()
    present = set(flags)
    return {
        "cpu_model": model,
        "cpu_simd_flags": [f for f in SIMD_FLAGS if f in present],
        "cpu_flags_sha256": hashlib.sha256(" ".join(sorted(present)).encode()).hexdigest()[:16],
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "machine": platform.machine(),
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE"),
        "packages": _versions("mujoco", "robosuite", "numba", "numpy", "torch"),
    }


def host_info() -> dict[str, Any]:
    """CPU model, its SIMD flags (and a hash of all its flags), cores this process may use, the
    BLAS library and kernel that threadpoolctl reports, torch's CPU capability and threads, and
    the versions of the numeric stack (MuJoCo among them). The loaded libraries are read at each
    call: a stage that has run has loaded the ones it used."""
    return {**_static(), "blas": _blas(), "torch": _torch()}
