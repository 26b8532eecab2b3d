"""Process-level settings that make the CPU forward and backward faster without changing a
value: the memory allocator's thresholds.

The network allocates and frees tensors of several megabytes many times per forward (the
occupancy tail's full-grid tensors are 14 MB at ``womd_small``, batch 8). glibc serves blocks
above its mmap threshold (dynamic, at most 32 MiB) with fresh ``mmap`` calls and returns freed
heap tops to the OS above its trim threshold, so every such tensor is paged in again, one page
fault per 4 KiB: 19 % of a ``womd_small`` batch-8 forward on the AMD machine
(``docs/results/design/forward_speed.md``). :func:`tune_allocator` keeps blocks up to 32 MiB
on the heap and freed memory in the process (peak RSS is then held, not returned: what a
planner or a training job wants). It is what PyTorch's CPU tuning guide does with jemalloc or
tcmalloc, in-process and without a preload. ``HPP_DEFAULT_MALLOC=1`` leaves glibc's defaults.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

#: glibc's ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks up to this size come from the heap (glibc's largest allowed mmap threshold on 64-bit).
MMAP_THRESHOLD_BYTES = 32 * 2**20
#: Freed heap memory is kept up to this much above the heap's top.
TRIM_THRESHOLD_BYTES = 2**30

_tuned: bool | None = None


def tune_allocator() -> bool:
    """Set glibc's mmap and trim thresholds (once per process; child processes forked after
    inherit them). ``True`` when set, ``False`` when not glibc or switched off."""
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    if os.environ.get("HPP_DEFAULT_MALLOC") == "1":
        return _tuned
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl): its allocator is left alone
        return _tuned
    _tuned = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )
    return _tuned
