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

A port is different while a live process still maps it: its listener died, but a writer elsewhere (the
aggregator, answering a killed fleet host) still pushes into it. A process started now would get the dead one's
participant id, hence its port number; Fast DDS 2.14 finds the port's lock file unheld, calls the port a zombie
and replaces the segment under the same name without marking the old one broken (eProsima/Fast-DDS #4728), so a
writer whose watchdog had not flagged the dead listener (it only checks listeners that were waiting) keeps
pushing into the orphaned segment and the new process never hears it. So a starting node takes those ports'
lock files itself and holds them while it lives (`keep_off_orphaned_ports`): Fast DDS then finds them locked and
moves this node's participant to a free port, and the writer, meeting a new locator, opens a fresh segment.

That is not enough on its own. Until a dead participant's lease runs out (20 s), every peer keeps sending to its
ports, and Fast DDS makes and unmakes their segments at each send: a writer that finds no listener creates the
segment, drops it at its next send, and its last reference removes the segment *and the port's named mutex*.
Another process inside the port's critical section at that moment (a new participant taking the port) then
shares it with the next writer, which does not find the half-made port's node, removes the segment and makes its
own: the new listener is left on an unlinked segment, healthy as far as it knows, and hears nothing again
(caught in the act: Fast DDS's warnings "Couldn't find port_node" from the aggregator and the restarted host in
the same millisecond). The lock files say nothing reliable meanwhile (Fast DDS removes them by name), so every
FLAME node writes down the ports it listens on (`record_own_ports`, in `flame_ports_<pid>_<start>`), and a
starting node keeps off the ports of every FLAME process that died less than `QUARANTINE_S` ago
(`keep_off_quarantined_ports`; the death is dated when a starting node first finds it). A record is written
whole by rename; the half-written one of a node killed before the rename is removed then too.

`python -m flame_transport.dds_shared_memory [--dry-run]` cleans by hand; every FLAME node cleans
before it starts (flame_transport.node_runner).

Fast DDS fills its segment when the participant starts, so every byte of it is RAM for the process's
life whatever the process sends. The shipped profile's 256 MB holds seven models of the paper's size;
a process told what it will send (`FLAME_DDS_SEGMENT_MB`, which `segment_env` computes from the largest
message and how many of them may be in flight at once) starts on a copy of that profile sized to it.
"""

from __future__ import annotations

import argparse
import fcntl
import math
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

SHM = Path("/dev/shm")
# A process creates its segment and maps it in one call of Fast DDS's: seconds are a wide margin, and a host
# restarted within them finds its predecessor's files (the kill-storm test restarts every 3-5 s).
MIN_AGE_S = float(os.environ.get("FLAME_DDS_STALE_AGE_S", "5"))
_SEGMENT = re.compile(r"^fastrtps_(?:port\d+|[0-9a-f]+)(?:_el)?$")
_PORT_MUTEX = re.compile(r"^sem\.(fastrtps_port\d+)_mutex$")
_PORT_LOCK = re.compile(r"^(fastrtps_port\d+)_el$")
# Fast DDS creates a port's lock file and locks it in two calls a few microseconds apart: a second is a wide margin.
LOCK_MIN_AGE_S = 1.0
_held_port_locks: dict[str, int] = {}  # lock file path -> our descriptor; the kernel lets go when we end
# Peers forget a dead participant when its lease (Fast DDS: 20 s) runs out; a wide margin over it.
QUARANTINE_S = float(os.environ.get("FLAME_DDS_PORT_QUARANTINE_S", "60"))
# Fast DDS tries 100 ports from a participant's own before it gives up starting it: keep off fewer than that.
MAX_QUARANTINED_PORTS = 64
_PORT_NAME = re.compile(r"^fastrtps_port\d+$")
_PORT_RECORD = re.compile(r"^flame_ports_(\d+)_(\d+)(\.dead)?$")  # the process's pid and start time
_PARTIAL_RECORD = re.compile(r"^\.flame_ports_(\d+)_(\d+)\.partial$")  # one being written, or a writer's leftover

PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
SEGMENT_ENV = "FLAME_DDS_SEGMENT_MB"
MIN_SEGMENT_MB, MAX_SEGMENT_MB = 16, 4096
SEGMENT_HEADROOM = 1.25  # CDR framing, the segment's own bookkeeping, and a message or two being freed
_SIZE_ELEMENTS = re.compile(r"<(segment_size|maxMessageSize)>\s*\d+\s*</\1>")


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


def _ctime_if_ours(path: Path) -> float | None:
    """When `path` was made, where it is this user's (only this user's files are ours to clean); None if gone."""
    try:
        info = path.stat()
    except FileNotFoundError:
        return None
    return info.st_ctime if info.st_uid == os.getuid() else None


def stale_files(shm: Path = SHM, now: float | None = None, used: set[str] | None = None) -> list[Path]:
    """The Fast DDS files under `shm` that no live process uses, oldest first."""
    if not shm.is_dir():
        return []
    used = _files_in_use(shm) if used is None else used
    now = time.time() if now is None else now
    stale: list[tuple[float, Path]] = []
    for path in shm.iterdir():
        mutex = _PORT_MUTEX.match(path.name)
        if not (_SEGMENT.match(path.name) or mutex):
            continue
        base = mutex.group(1) if mutex else path.name.removesuffix("_el")
        if path.name in used or base in used or f"{base}_el" in used:
            continue
        created = _ctime_if_ours(path)
        if created is not None and now - created >= MIN_AGE_S:
            stale.append((created, path))
    return [path for _, path in sorted(stale)]


def remove_stale_files(shm: Path = SHM, now: float | None = None, used: set[str] | None = None) -> Cleanup:
    removed = freed = 0
    for path in stale_files(shm, now, used):
        try:
            size = path.stat().st_blocks * 512  # what it held of RAM (segments are sparse)
            path.unlink()
        except (FileNotFoundError, PermissionError):
            continue
        removed, freed = removed + 1, freed + size
    return Cleanup(removed, freed)


def _take_lock(path: Path, create: bool = False) -> int | None:
    """A descriptor holding `path`'s exclusive flock, or None where a live process holds it (or it is gone)."""
    try:
        fd = os.open(path, os.O_RDONLY | (os.O_CREAT if create else 0), 0o666)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        if os.fstat(fd).st_ino == path.stat().st_ino:  # not removed and made again while we locked it
            return fd
    except OSError:
        pass
    os.close(fd)
    return None


def keep_off_orphaned_ports(shm: Path = SHM, now: float | None = None, used: set[str] | None = None) -> list[str]:
    """Hold, for this process's life, the lock of every port whose listener died while a live process still maps
    it, so that our participant does not take that port (see the module's doc). Returns the ports newly held."""
    if not shm.is_dir():
        return []
    used = _files_in_use(shm) if used is None else used
    now = time.time() if now is None else now
    held = []
    for path in sorted(shm.iterdir()):
        port = _PORT_LOCK.match(path.name)
        if not port or port.group(1) not in used or str(path) in _held_port_locks:
            continue
        created = _ctime_if_ours(path)
        if created is None or now - created < LOCK_MIN_AGE_S:
            continue
        fd = _take_lock(path)
        if fd is not None:
            _held_port_locks[str(path)] = fd
            held.append(port.group(1))
    return held


def _start_time(pid: int) -> int | None:
    """When process `pid` started (clock ticks since boot), or None where there is none: a pid may be reused."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])  # field 22; the name before ")" may hold spaces


class PortRecordError(OSError):
    pass


_own_record: Path | None = None  # what record_own_ports wrote, for forget_own_ports to remove


def record_own_ports(shm: Path = SHM) -> list[str]:
    """Write down the ports this process's participant listens on (the lock files Fast DDS holds for us, not
    those we hold to keep off), for `keep_off_quarantined_ports` after our death. Call once the node exists."""
    ports = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed while we looked
            continue
        port = _PORT_LOCK.match(Path(target).name)
        if port and Path(target).parent == shm and target not in _held_port_locks:
            ports.add(port.group(1))
    if not ports or not shm.is_dir():
        return []
    global _own_record
    record = shm / f"flame_ports_{os.getpid()}_{_start_time(os.getpid())}"
    partial = record.with_name(f".{record.name}.partial")
    try:
        partial.write_text(" ".join(sorted(ports)) + "\n")
        partial.replace(record)  # whole or not at all: a reader never sees half a list
    except OSError as err:  # /dev/shm full: the node runs on, only less guarded
        partial.unlink(missing_ok=True)
        raise PortRecordError(f"could not write down this node's Fast DDS ports in {record}: {err.strerror}; "
                              "a node started after its death may take them while peers still write there") from None
    _own_record = record
    return sorted(ports)


def forget_own_ports() -> None:
    """A process that ends normally says goodbye to its peers, so its ports need no quarantine."""
    global _own_record
    if _own_record is None:
        return
    try:
        _own_record.unlink(missing_ok=True)
    except OSError:  # not ours to remove (a changed /dev/shm): it expires with the quarantine
        pass
    _own_record = None


def _alive(record_name: re.Match) -> bool:
    """Whether the process a record's name gives (its pid, then its start time) still runs."""
    return _start_time(int(record_name.group(1))) == int(record_name.group(2))


def _quarantined_ports(shm: Path, now: float) -> set[str]:
    """The ports of the FLAME processes that died less than QUARANTINE_S ago, the latest deaths' first and at
    most MAX_QUARANTINED_PORTS of them; older records are removed."""
    deaths: list[tuple[float, list[str]]] = []
    for path in shm.iterdir():
        partial = _PARTIAL_RECORD.match(path.name)
        if partial and not _alive(partial):
            try:
                path.unlink(missing_ok=True)  # its writer died between writing and renaming: a few bytes, no ports
            except OSError:  # another user's: not ours to remove
                pass
            continue
        record = _PORT_RECORD.match(path.name)
        if not record:
            continue
        if not record.group(3):
            if _alive(record):
                continue  # its ports are locked by its own participant
            dead = path.with_name(path.name + ".dead")
            try:
                path.rename(dead)  # dates the death: a rename sets the file's ctime
            except FileNotFoundError:  # another starting node renamed it first
                pass
            except OSError:  # another user's record: its ports still count, dated by its start
                dead = path
            path = dead
        try:
            died = path.stat().st_ctime
            if now - died >= QUARANTINE_S:
                path.unlink()
                continue
            deaths.append((died, [port for port in path.read_text().split() if _PORT_NAME.match(port)]))
        except OSError:  # gone meanwhile, or not ours to read or remove
            continue
    ports: set[str] = set()
    for _, theirs in sorted(deaths, reverse=True):
        if len(ports) + len(theirs) > MAX_QUARANTINED_PORTS:
            break
        ports.update(theirs)
    return ports


def keep_off_quarantined_ports(shm: Path = SHM, now: float | None = None) -> list[str]:
    """Hold, for this process's life, the lock of every port of a recently dead FLAME process (see the module's
    doc), making its lock file where Fast DDS has removed it. Returns the ports newly held."""
    if not shm.is_dir():
        return []
    now = time.time() if now is None else now
    held = []
    for port in sorted(_quarantined_ports(shm, now)):
        path = shm / f"{port}_el"
        if str(path) in _held_port_locks:
            continue
        fd = _take_lock(path, create=True)
        if fd is not None:
            _held_port_locks[str(path)] = fd
            held.append(port)
    return held


def clean_before_start(shm: Path = SHM) -> tuple[Cleanup, list[str]]:
    """What a node does before its participant starts: remove the stale files and keep off the orphaned and the
    quarantined ports, judged on one look at which files live processes use (removing unused files leaves that
    look true)."""
    if not shm.is_dir():
        return Cleanup(0, 0), []
    used = _files_in_use(shm)
    cleaned = remove_stale_files(shm, used=used)
    avoided = keep_off_orphaned_ports(shm, used=used) + keep_off_quarantined_ports(shm)
    return cleaned, sorted(set(avoided))


def segment_mb(largest_message_bytes: int, in_flight: int) -> int:
    """The segment a process needs to have `in_flight` messages of `largest_message_bytes` out at once
    (a writer's sample stays in its segment until every local reader has taken it), plus one more."""
    if largest_message_bytes < 0 or in_flight < 1:
        raise ValueError(f"largest_message_bytes {largest_message_bytes} and in_flight {in_flight}: "
                         "want a size >= 0 and at least one message")
    wanted = (in_flight + 1) * largest_message_bytes * SEGMENT_HEADROOM / 2**20
    return min(MAX_SEGMENT_MB, max(MIN_SEGMENT_MB, math.ceil(wanted)))


def segment_env(largest_message_bytes: int, in_flight: int = 1) -> dict[str, str]:
    """What to add to a process's environment so that it maps the segment its messages need."""
    return {SEGMENT_ENV: str(segment_mb(largest_message_bytes, in_flight))}


class SegmentSizeError(ValueError):
    """FLAME_DDS_SEGMENT_MB is not a size this process can start with."""


def shipped_profile() -> Path:
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("flame_transport")) / "config" / "fastdds.xml"


def apply_segment_size(environ=os.environ) -> Path | None:
    """Point this process at a copy of the shipped profile whose segment is FLAME_DDS_SEGMENT_MB, before its
    participant starts. Returns that copy; None where no size is asked for, or where the profile in use is
    the user's own (theirs wins: its size is theirs to choose)."""
    text = environ.get(SEGMENT_ENV, "").strip()
    if not text:
        return None
    try:
        size_mb = int(text)
    except ValueError:
        size_mb = None
    if size_mb is None or not MIN_SEGMENT_MB <= size_mb <= MAX_SEGMENT_MB:
        raise SegmentSizeError(f"{SEGMENT_ENV}={text!r}: want a whole number of MB from {MIN_SEGMENT_MB} "
                               f"to {MAX_SEGMENT_MB}")
    shipped = shipped_profile()
    current = environ.get(PROFILE_ENV)
    if current and Path(current).resolve() != shipped.resolve() and not _is_sized_copy(Path(current)):
        return None
    size = size_mb * 2**20
    profile, count = _SIZE_ELEMENTS.subn(lambda m: f"<{m.group(1)}>{size}</{m.group(1)}>", shipped.read_text())
    if count != 2:
        raise SegmentSizeError(f"{shipped}: expected one segment_size and one maxMessageSize, found {count}")
    folder = Path(tempfile.gettempdir()) / f"flame-fastdds-{os.getuid()}"
    folder.mkdir(mode=0o700, exist_ok=True)
    if folder.stat().st_uid != os.getuid():
        raise SegmentSizeError(f"{folder} belongs to another user: set TMPDIR to a folder of yours")
    path = folder / f"fastdds_segment_{size_mb}MB.xml"
    if not (path.is_file() and path.read_text() == profile):  # processes starting together may all write it
        scratch = folder / f".{path.name}.{os.getpid()}"
        scratch.write_text(profile)
        os.replace(scratch, path)
    environ[PROFILE_ENV] = str(path)
    return path


def _is_sized_copy(path: Path) -> bool:
    """A profile `apply_segment_size` wrote (a node started by one that was already sized inherits it)."""
    return path.parent.name == f"flame-fastdds-{os.getuid()}" and path.name.startswith("fastdds_segment_")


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
