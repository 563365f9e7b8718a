"""flame_transport.memory: large buffers reused from the heap, and given back when idle."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flame_transport.memory import HUGE_PAGES_TUNABLE, _huge_pages_on_request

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


def probe_env(**env) -> dict:
    """This environment without a glibc tunable it may have inherited (./flame sets one), plus `env`."""
    return {**{k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}, **env}


def probe(**env) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", PROBE], env=probe_env(**env),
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
    out = subprocess.run([sys.executable, "-c", IDLE_PROBE], env=probe_env(), capture_output=True, text=True,
                         check=True).stdout
    base, held, freed, idle = map(int, out.split())
    assert held - base > 150 and freed - base > 150  # kept for reuse right after it is freed
    assert idle - base < 40


HUGE_PAGES_PROBE = r"""
import ctypes, os, resource
from flame_transport.memory import keep_large_buffers, restart_with_huge_pages
print("started", os.getpid(), flush=True)
restart_with_huge_pages()
keep_large_buffers(retain_mb=16)
libc = ctypes.CDLL("libc.so.6")
block = bytes(40_000_000)
faults = []
for _ in range(5):
    libc.malloc_trim(0)  # what the watcher does to an idle process: the next buffer is new memory
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    copy = bytearray(block)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    del copy
print(os.environ.get("GLIBC_TUNABLES", "-"), sorted(faults)[2])
"""

needs_huge_pages = pytest.mark.skipif(not _huge_pages_on_request(),
                                      reason="transparent huge pages are not given on request here")


def huge_pages_probe(**env) -> tuple[list[str], str, int]:
    lines = subprocess.run([sys.executable, "-c", HUGE_PAGES_PROBE], env=probe_env(**env), capture_output=True,
                           text=True, check=True).stdout.splitlines()
    tunables, faults = lines[-1].split()
    return lines[:-1], tunables, int(faults)


@needs_huge_pages
def test_memory_given_back_comes_again_in_huge_pages_after_one_restart():
    starts, tunables, faults = huge_pages_probe()
    assert len(starts) == 2 and starts[0] == starts[1]  # ran again from the top, as the same process
    assert tunables == HUGE_PAGES_TUNABLE
    _, untuned, untuned_faults = huge_pages_probe(FLAME_MALLOC="default")
    assert untuned == "-" and untuned_faults > 5000  # a 40 MB buffer in 4 KiB pages: about 10 000 faults
    assert faults < untuned_faults / 20


@needs_huge_pages
def test_a_tunable_of_the_users_own_is_left_alone():
    starts, tunables, faults = huge_pages_probe(GLIBC_TUNABLES="glibc.malloc.hugetlb=0")
    assert len(starts) == 1 and tunables == "glibc.malloc.hugetlb=0" and faults > 5000
    starts, tunables, _ = huge_pages_probe(GLIBC_TUNABLES="glibc.malloc.tcache_count=0")
    assert len(starts) == 2 and tunables == f"glibc.malloc.tcache_count=0:{HUGE_PAGES_TUNABLE}"


@needs_huge_pages
def test_a_node_started_without_the_tunable_runs_with_it(fleet):
    robot = fleet.client("robot_1", env={"GLIBC_TUNABLES": None})
    environ = Path(f"/proc/{robot.popen.pid}/environ")
    deadline = time.monotonic() + 60
    while f"GLIBC_TUNABLES={HUGE_PAGES_TUNABLE}".encode() not in environ.read_bytes().split(b"\0"):
        assert robot.popen.poll() is None, robot.log()
        assert time.monotonic() < deadline, "the robot still runs without glibc's huge-page tunable"
        time.sleep(0.1)
    time.sleep(2)
    assert robot.popen.poll() is None, robot.log()  # and it goes on serving
