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

XLA's CPU runtime has the same problem at a larger scale: each execution of a train
step allocates its temporaries (hundreds of MB for the demo's tiny model), above the
32 MiB that glibc lets the mmap threshold reach, so every step faults them in 4 KiB
page by page (a quarter of the demo step's CPU time went to the kernel). glibc's
`glibc.malloc.hugetlb=1` tunable makes malloc ask for transparent huge pages for such
chunks, 512 times fewer faults; a tunable is read when the process starts, so
`launch.py` re-runs itself once with it set (`reexec_with_hugepages`), before anything
heavy is imported.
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

HUGEPAGE_TUNABLE = "glibc.malloc.hugetlb=1"
_THP_MODE = "/sys/kernel/mm/transparent_hugepage/enabled"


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


def hugepage_environ(environ=None, thp_mode_file: str = _THP_MODE) -> dict | None:
    """`environ` with glibc's huge-page tunable added, or None when it would change
    nothing: not Linux, RANGEFORMER_MALLOC=default, already set, or transparent huge pages
    off or given to every large mapping anyway (mode "never" / "always")."""
    environ = dict(os.environ if environ is None else environ)
    if not sys.platform.startswith("linux") or environ.get("RANGEFORMER_MALLOC") == "default":
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb=" in tunables:
        return None
    try:
        with open(thp_mode_file) as f:
            mode = f.read()
    except OSError:
        return None
    if "[madvise]" not in mode:
        return None
    environ["GLIBC_TUNABLES"] = ":".join(t for t in (tunables, HUGEPAGE_TUNABLE) if t)
    return environ


def reexec_with_hugepages() -> None:
    """Replace this process by itself (same interpreter, flags and arguments) with the
    huge-page tunable set; returns only when `hugepage_environ` says there is no need."""
    environ = hugepage_environ()
    if environ is not None:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], environ)
