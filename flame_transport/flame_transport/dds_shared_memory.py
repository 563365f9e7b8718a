"""Fast DDS shared-memory files that no live process uses, found and removed.

Every ROS process maps a Fast DDS segment of its own in /dev/shm (`fastrtps_<id>`, 281 MB with the
project's profile, see config/fastdds.xml) and the ports it listens on (`fastrtps_port<N>`); it holds
each one's lock file (`…_el`) open, and takes a named mutex (`sem.fastrtps_port<N>_mutex`) while it
opens a port. A process that ends normally removes its own; one killed by SIGKILL or the OOM killer
leaves them, and /dev/shm is RAM: an afternoon of crashes once left 5.6 GB of a 24 GB machine there.

A file is stale when no live process maps it or holds it open and it is older than `MIN_AGE_S` (a
process starting beside us may have created its file a moment before mapping it). A port's mutex
goes with its port. Only this user's files are considered, and only the processes this user may
inspect are looked at (a process it may not read is another user's, or not a ROS node).

`python -m flame_transport.dds_shared_memory [--dry-run]` cleans by hand; every FLAME node cleans
before it starts (flame_transport.node_runner).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

SHM = Path("/dev/shm")
MIN_AGE_S = float(os.environ.get("FLAME_DDS_STALE_AGE_S", "30"))  # tests of kill storms lower it
_SEGMENT = re.compile(r"^fastrtps_(?:port\d+|[0-9a-f]+)(?:_el)?$")
_PORT_MUTEX = re.compile(r"^sem\.(fastrtps_port\d+)_mutex$")


@dataclass(frozen=True)
class Cleanup:
    removed: int
    freed_bytes: int


def _files_in_use(shm: Path) -> set[str]:
    """The names under `shm` that some process we may inspect maps or holds open."""
    prefix = f"{shm}/"
    used: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            for line in (proc / "maps").read_text().splitlines():
                at = line.find(prefix)
                if at >= 0:
                    used.add(line[at + len(prefix):].removesuffix(" (deleted)"))
            for fd in (proc / "fd").iterdir():
                target = os.readlink(fd)
                if target.startswith(prefix):
                    used.add(target[len(prefix):])
        except (FileNotFoundError, ProcessLookupError):  # it ended while we looked: what it used is free
            continue
        except PermissionError:
            continue
    return used


def stale_files(shm: Path = SHM, now: float | None = None) -> list[Path]:
    """The Fast DDS files under `shm` that no live process uses, oldest first."""
    if not shm.is_dir():
        return []
    used = _files_in_use(shm)
    me = os.getuid()
    now = time.time() if now is None else now
    stale: list[tuple[float, Path]] = []
    for path in shm.iterdir():
        mutex = _PORT_MUTEX.match(path.name)
        if not (_SEGMENT.match(path.name) or mutex):
            continue
        base = mutex.group(1) if mutex else path.name.removesuffix("_el")
        if path.name in used or base in used or f"{base}_el" in used:
            continue
        try:
            info = path.stat()
        except FileNotFoundError:
            continue
        if info.st_uid == me and now - info.st_ctime >= MIN_AGE_S:
            stale.append((info.st_ctime, path))
    return [path for _, path in sorted(stale)]


def remove_stale_files(shm: Path = SHM, now: float | None = None) -> Cleanup:
    removed = freed = 0
    for path in stale_files(shm, now):
        try:
            size = path.stat().st_blocks * 512  # what it held of RAM (segments are sparse)
            path.unlink()
        except (FileNotFoundError, PermissionError):
            continue
        removed, freed = removed + 1, freed + size
    return Cleanup(removed, freed)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="list what would go, remove nothing")
    args = parser.parse_args(argv)
    if args.dry_run:
        files = stale_files()
        for path in files:
            print(path)
        print(f"{len(files)} stale file(s) holding {sum(p.stat().st_blocks * 512 for p in files) / 1e6:.1f} MB of RAM")
        return 0
    done = remove_stale_files()
    print(f"removed {done.removed} stale Fast DDS file(s), {done.freed_bytes / 1e6:.1f} MB of RAM freed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
