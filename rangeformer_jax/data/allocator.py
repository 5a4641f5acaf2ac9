"""Keep freed multi-megabyte numpy buffers in the process heap (glibc only).

A training record allocates and frees a few dozen arrays of 0.5-3 MB (coordinates,
scatter keys, 64x2048x6 images). glibc serves each from a fresh `mmap` and returns it
to the kernel on free, so every page is faulted in and zeroed again on the next scan:
about a third of the rasterization time and of a worker's record time (BENCHMARKS.md).
Raising the mmap and trim thresholds lets those buffers be reused from the heap, the
same effect as the `MALLOC_MMAP_THRESHOLD_` / `MALLOC_TRIM_THRESHOLD_` environment
variables, set from inside the process.

The data loader calls `tune_allocator()` in every process that builds records (the
main process and each grain worker); the benchmarks call it before timing ours and the
peers' code alike. The cost is up to `trim_bytes` of freed memory kept by the process.
Set `RANGEFORMER_MALLOC=default` to leave the allocator alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc caps M_MMAP_THRESHOLD at 32 MiB on 64-bit systems; larger values are rejected.
MMAP_BYTES = 32 * 2**20
TRIM_BYTES = 256 * 2**20

_state: dict[str, bool] = {}


def tune_allocator(mmap_bytes: int = MMAP_BYTES, trim_bytes: int = TRIM_BYTES) -> bool:
    """Raise glibc's mmap/trim thresholds once per process; True when they are set.

    A no-op (False) off Linux/glibc or with RANGEFORMER_MALLOC=default.
    """
    if "tuned" in _state:
        return _state["tuned"]
    ok = False
    if sys.platform.startswith("linux") and os.environ.get("RANGEFORMER_MALLOC") != "default":
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # musl or another libc: nothing to tune
            mallopt = None
        if mallopt is not None:
            mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            ok = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_bytes))) and bool(
                mallopt(_M_TRIM_THRESHOLD, int(trim_bytes))
            )
    _state["tuned"] = ok
    return ok


def is_tuned() -> bool:
    """Whether `tune_allocator` has set the thresholds in this process."""
    return _state.get("tuned", False)
