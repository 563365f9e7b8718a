"""Large buffers kept in the process heap instead of mapped afresh for every message.

glibc serves every allocation above its mmap threshold (at most 32 MiB, however it adapts) with a
fresh mapping and unmaps it on free; a model of tens of MB arrives as a few such buffers (the DDS
sample, the deserialized message, Python's bytes, the decoded arrays), so every message pays a page
fault per 4 KiB on each of them: on a virtual machine that costs more than the copies themselves
(measured: a 35 MB copy 17 ms into fresh pages, 2.5 ms into reused ones). `keep_large_buffers()`
raises the threshold so that such buffers come from the heap and are reused, and puts every thread
on the main arena (a thread's own arena is capped at 64 MiB and drops whole heaps when they empty).

A heap that keeps freed buffers holds on to memory, so a watcher thread hands free heap memory back
to the system (`malloc_trim`) once more than `retain_mb` of it has been free for a second: a message's
buffers are reused while it is handled, a robot idle between rounds gives them back.

Memory handed back is faulted in again at the next message, 4 KiB at a time, unless the heap asks for
transparent huge pages, which glibc does only when told at start-up (GLIBC_TUNABLES, read before
`main`): `restart_with_huge_pages()`, a node executable's first step (`executable.start`), re-executes
the process once with `glibc.malloc.hugetlb=1` where the kernel gives huge pages on request (measured:
a 35 MB buffer into fresh memory 27 ms in 4 KiB pages, 7 ms in huge pages; a 20-robot round's robots
faulted 852 k times, 138 k with huge pages).

FLAME_MALLOC=default leaves glibc's behaviour alone; FLAME_MALLOC=<retain_mb> sets how much free heap
a process keeps. A GLIBC_TUNABLES of your own that names glibc.malloc.hugetlb is left as it is.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import threading
from pathlib import Path

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
MMAP_THRESHOLD_MB = 512  # larger buffers than this still get a mapping of their own
WATCH_PERIOD_S = 1.0
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"  # madvise(MADV_HUGEPAGE) on the heap; glibc 2.35 and later
THP_MODE_FILE = Path("/sys/kernel/mm/transparent_hugepage/enabled")  # e.g. "always [madvise] never"
_applied = False


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def _huge_pages_on_request() -> bool:
    """The kernel gives transparent huge pages to memory that asks (mode `madvise`: with `always` every heap
    has them unasked, with `never` none does) and glibc knows how to ask."""
    try:
        mode = THP_MODE_FILE.read_text()
        major, minor = (int(part) for part in os.confstr("CS_GNU_LIBC_VERSION").split()[1].split(".")[:2])
    except (OSError, ValueError, AttributeError, IndexError):  # no THP, or not glibc
        return False
    return "[madvise]" in mode and (major, minor) >= (2, 35)


def restart_with_huge_pages() -> None:
    """Re-execute this process with glibc's heap in transparent huge pages, once, before anything starts:
    its environment (and so every process it starts) carries the tunable; returns where that is done
    already, not wanted (FLAME_MALLOC=default, a GLIBC_TUNABLES naming glibc.malloc.hugetlb) or
    not possible here. Only for a program's first lines: what ran before it runs again."""
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if (os.environ.get("FLAME_MALLOC") == "default" or "glibc.malloc.hugetlb=" in tunables
            or not sys.platform.startswith("linux") or not _huge_pages_on_request()):
        return
    os.environ["GLIBC_TUNABLES"] = f"{tunables}:{HUGE_PAGES_TUNABLE}" if tunables else HUGE_PAGES_TUNABLE
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, sys.orig_argv)


def keep_large_buffers(retain_mb: int = 64) -> bool:
    """Tune glibc's malloc for large messages, once per process, before threads start; True when applied."""
    global _applied
    if _applied:
        return True
    setting = os.environ.get("FLAME_MALLOC", "")
    if not sys.platform.startswith("linux") or setting == "default":
        return False
    if setting:
        try:
            retain_mb = int(setting)
        except ValueError:
            print(f"FLAME_MALLOC={setting!r} is neither 'default' nor a size in MB; ignored", file=sys.stderr)
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt, trim, info = libc.mallopt, libc.malloc_trim, libc.mallinfo2
    except (OSError, AttributeError):  # not glibc, or older than 2.33
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    info.restype = _MallInfo2
    threshold = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MB << 20) or mallopt(M_MMAP_THRESHOLD, 32 << 20)
    # The top of the heap is trimmed by the watcher too; glibc alone would trim it on every free.
    if not (threshold and mallopt(M_TRIM_THRESHOLD, MMAP_THRESHOLD_MB << 20) and mallopt(M_ARENA_MAX, 1)):
        return False
    _applied = True
    threading.Thread(target=_watch, args=(info, trim, retain_mb << 20), name="flame-heap-trim", daemon=True).start()
    return True


def _watch(info, trim, retain: int) -> None:
    free_before = 0
    event = threading.Event()
    while not event.wait(WATCH_PERIOD_S):
        free = info().fordblks
        if free > retain and free_before > retain:  # free for a whole period: not about to be reused
            trim(0)
            free = info().fordblks
        free_before = free
