"""flame_transport.memory: large buffers reused from the heap, and given back when idle."""

import subprocess
import sys

PROBE = r"""
import resource, sys, time
from flame_transport.memory import keep_large_buffers
applied = keep_large_buffers(retain_mb=16)
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = bytes(40_000_000)
bytearray(block)  # the first buffer of its size is new memory either way
before = faults()
for _ in range(5):
    copy = bytearray(block)
    del copy
print(applied, (faults() - before) // 5)
"""


def probe(**env) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", PROBE], env={**__import__("os").environ, **env},
                         capture_output=True, text=True, check=True).stdout.split()
    return out[0], int(out[1])


def test_a_large_buffer_is_reused_instead_of_faulted_in_again():
    applied, faults = probe()
    assert applied == "True"
    untuned_applied, untuned_faults = probe(FLAME_MALLOC="default")
    assert untuned_applied == "False"
    assert untuned_faults > 5000  # every 40 MB copy maps fresh pages: about 10 000 faults
    assert faults < untuned_faults / 10


IDLE_PROBE = r"""
import time
from flame_transport.memory import WATCH_PERIOD_S, keep_large_buffers
def rss_mb():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS:")) // 1024
keep_large_buffers(retain_mb=16)
base = rss_mb()
blocks = [bytearray(40_000_000) for _ in range(4)]
for b in blocks:
    b[::4096] = b"\x01" * len(b[::4096])  # touch every page
held = rss_mb()
del blocks, b
freed = rss_mb()
time.sleep(3 * WATCH_PERIOD_S)
print(base, held, freed, rss_mb())
"""


def test_free_heap_memory_goes_back_to_the_system_once_idle():
    base, held, freed, idle = map(int, subprocess.run([sys.executable, "-c", IDLE_PROBE], capture_output=True,
                                                        text=True, check=True).stdout.split())
    assert held - base > 150 and freed - base > 150  # kept for reuse right after it is freed
    assert idle - base < 40
