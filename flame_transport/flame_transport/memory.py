"""Large buffers kept in the process heap instead of mapped afresh for every message.

glibc serves every allocation above its mmap threshold (at most 32 MiB, however it adapts) with a
fresh mapping and unmaps it on free; a model of tens of MB arrives as a few such buffers (the DDS
sample, the deserialized message, Python's bytes, the decoded arrays), so every message pays a page
fault per 4 KiB on each of them: on a virtual machine that costs more than the copies themselves
(measured: a 35 MB copy 17 ms into fresh pages, 2.5 ms into reused ones). `keep_large_buffers()`
raises the threshold so that such buffers come from the heap and are reused, puts every thread on
the main arena (a thread's own arena is capped at 64 MiB and drops whole heaps when they empty), and
keeps up to `trim_mb` of free heap mapped. The price is a resident size closer to the process's peak.

Set FLAME_MALLOC=default to leave glibc's behaviour alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
_applied = False


def keep_large_buffers(mmap_mb: int = 512, trim_mb: int = 512) -> bool:
    """Tune glibc's malloc for large messages, once per process, before threads start; True when applied."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux") or os.environ.get("FLAME_MALLOC", "") == "default":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no such knobs that matter here)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    threshold = mallopt(M_MMAP_THRESHOLD, mmap_mb << 20) or mallopt(M_MMAP_THRESHOLD, 32 << 20)  # older glibc caps it
    _applied = bool(threshold and mallopt(M_TRIM_THRESHOLD, trim_mb << 20) and mallopt(M_ARENA_MAX, 1))
    return _applied
