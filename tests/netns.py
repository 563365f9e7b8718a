"""A private network for tests: a hub namespace and host namespaces, each host on its own veth link.

    net = Topology(["a", "b"]).build()        # or: with Topology(["a", "b"]) as net: ...
    fleet.toy_aggregator(run_dir, **net.on("hub"))
    fleet.client("robot_0", **net.on("a"))    # tests/fleet.py: netns= and env= for any process
    net.rate_limit("a", "50mbit")
    net.cut("b"); ...; net.restore("b")
    net.close()                               # always: a fixture's finally, after the processes stopped

The hub is the aggregator's host. Host k (k = 1, 2, ...) is joined to it by a veth pair, 10.213.<k>.1/24
on the hub side and 10.213.<k>.2/24 on the host side; loopback is up everywhere and multicast on for every
veth. Nothing is routed between hosts and nothing leaves the namespaces: the addresses exist only inside
them, whatever the machine's own network uses. Names carry this process's pid (`flt<pid>-hub`,
`flt<pid>-a`, veths `h<pid>-<k>` / `v<pid>-<k>`), so runs side by side do not meet; `close()` removes the
namespaces (and with them the veths) and never raises; `build()` first removes those left by runs whose
process is gone (a killed pytest), and fails with NetnsUnavailable (tests skip on `unavailable_reason()`)
where namespaces cannot be made. `build()` and `restore()` return once the kernel reports both ends of
each link up: it does so up to a second after `ip link set up`, and Fast DDS takes the interfaces that
are running when a participant starts and does not look again (measured: a process started a moment too
early had sockets on 0.0.0.0 only, announced nothing on its link and was never discovered).

DDS over the links (`dds_env`, which `on` hands to tests/fleet.py):

- `ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`: tests/fleet.py puts its processes on LOCALHOST, which would
  keep discovery on each namespace's own loopback.
- UDPv4 only. Fast DDS also gives processes of one machine shared memory, and /dev/shm is the same in
  every network namespace: a path that would bypass the veths. `FASTDDS_BUILTIN_TRANSPORTS=UDPv4` is
  honoured by this Fast DDS (2.14) only when no XML profile names transports, and ./flame's profile
  (flame_transport/config/fastdds.xml: shared memory plus UDP, built-in transports off) does, so
  `dds_env` also drops FASTRTPS_DEFAULT_PROFILES_FILE (and skips a default XML file). Measured: with
  the profile every participant maps /dev/shm/fastrtps_* segments and ports, the variable set or not;
  without it, none (`shared_memory_segments` checks a running process; tests/test_network.py does).
- Discovery: multicast (SUBNET's default) plus `ROS_STATIC_PEERS`, unicast to the hub's address on the
  host's link (in the hub: every host's address). Multicast alone reaches both hosts here -- Fast DDS
  sends its announcements from a socket on each interface, and the hub has one per host -- and finds a
  host again within a second or two of its link coming back; so do the static peers alone. Both are on
  so that discovery does not hang on multicast, which a routed or wireless network between a robot and
  its aggregator often does not carry; `dds_env(place, static_peers=False)` gives multicast only.

What Fast DDS does when a link is cut (measured with a publisher and listeners across the links, and in
tests/test_network.py): for less than the participant lease (20 s by default; announcements every 3 s)
the participants stay matched and traffic resumes the moment the link is up, reliable samples written
meanwhile included; for longer, each side drops the other's participant (and its endpoints) 20 s after
the cut, and once the link is up the next announcement, from either side, rediscovers them by itself:
0.2-2 s after the carrier is back.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

SUBNET = "10.213"  # 10.213.<k>.0/24 for host k, inside this topology's namespaces only
PREFIX = "flt"     # namespace names: flt<pid>-hub, flt<pid>-<host>


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be made here (not root, no CAP_NET_ADMIN, no iproute2)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip() or done.stdout.strip()}")
    return done


def _tc(*args: str) -> None:
    done = subprocess.run(["tc", *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        raise RuntimeError(f"tc {' '.join(args)}: {done.stderr.strip()}")


def unavailable_reason() -> str:
    """Why namespaces cannot be made on this machine, or "" when they can."""
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    if shutil.which("tc") is None:
        return "iproute2's `tc` is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN); run as root, as CI does"
    probe = f"{PREFIX}{os.getpid()}-probe"
    done = _ip("netns", "add", probe, check=False)
    if done.returncode != 0:
        return f"cannot create a network namespace: {done.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return ""


@dataclass
class Host:
    name: str
    index: int       # k: the link is 10.213.<k>.0/24
    netns: str       # the host's namespace
    hub_veth: str    # the link's end in the hub
    host_veth: str   # the link's end in the host

    @property
    def address(self) -> str:
        return f"{SUBNET}.{self.index}.2"

    @property
    def hub_address(self) -> str:
        return f"{SUBNET}.{self.index}.1"


class Topology:
    def __init__(self, hosts: list[str], tag: str | None = None):
        if (len(set(hosts)) != len(hosts) or "hub" in hosts
                or not all(re.fullmatch(r"[a-z0-9]{1,8}", h) for h in hosts)):
            raise ValueError(f"host names must be distinct, 1-8 lowercase letters or digits, not 'hub': {hosts}")
        self.tag = tag or str(os.getpid())
        self.hub = f"{PREFIX}{self.tag}-hub"
        self.hosts = {name: Host(name, k, f"{PREFIX}{self.tag}-{name}", f"h{self.tag}-{k}", f"v{self.tag}-{k}")
                      for k, name in enumerate(hosts, 1)}
        self._made: list[str] = []

    # -- building and tearing down -----------------------------------------------------
    def build(self) -> Topology:
        reason = unavailable_reason()
        if reason:
            raise NetnsUnavailable(reason)
        remove_stale()
        try:
            self._add_netns(self.hub)
            for host in self.hosts.values():
                self._add_netns(host.netns)
                # Both ends made in their namespaces at once: the names never exist in the caller's.
                _ip("link", "add", host.hub_veth, "netns", self.hub, "type", "veth",
                    "peer", "name", host.host_veth, "netns", host.netns)
                for netns, dev, addr in ((self.hub, host.hub_veth, host.hub_address),
                                         (host.netns, host.host_veth, host.address)):
                    _ip("-n", netns, "addr", "add", f"{addr}/24", "dev", dev)
                    _ip("-n", netns, "link", "set", dev, "multicast", "on", "up")
            for host in self.hosts.values():
                self._wait_until_up(host)
        except BaseException:
            self.close()
            raise
        return self

    def _operstate(self, netns: str, dev: str) -> str:
        return _ip("netns", "exec", netns, "cat", f"/sys/class/net/{dev}/operstate").stdout.strip()

    def _wait_until_up(self, host: Host, timeout: float = 10.0) -> None:
        """The kernel reports a veth's carrier up to a second after both ends are up. Fast DDS takes the
        interfaces that are running when a participant starts, and never looks again: a process started
        before then would speak on loopback only, for good."""
        deadline = time.monotonic() + timeout
        ends = ((self.hub, host.hub_veth), (host.netns, host.host_veth))
        while not all(self._operstate(netns, dev) == "up" for netns, dev in ends):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the link to host {host.name} is not up after {timeout:g} s")
            time.sleep(0.05)

    def _add_netns(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def close(self) -> None:
        """Remove the namespaces (their veths go with them); never raises."""
        for name in reversed(self._made):
            _ip("netns", "del", name, check=False)
        self._made = []

    def __enter__(self) -> Topology:
        return self.build()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- running processes inside ----------------------------------------------------------
    def netns(self, place: str) -> str:
        """The namespace of "hub" or of a host."""
        return self.hub if place == "hub" else self.hosts[place].netns

    def on(self, place: str) -> dict:
        """`netns` and `env` for tests/fleet.py's Fleet.start, aggregator, client: a process in "hub" or
        in a host, speaking DDS over the links."""
        return {"netns": self.netns(place), "env": self.dds_env(place)}

    def dds_env(self, place: str, static_peers: bool = True) -> dict[str, str | None]:
        """Environment overrides for a ROS 2 process in "hub" or a host (None: remove the variable); see
        the module's docstring."""
        if place == "hub":
            peers = [h.address for h in self.hosts.values()]
        else:
            peers = [self.hosts[place].hub_address]
        return {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
                "ROS_STATIC_PEERS": ";".join(peers) if static_peers else None,
                "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4", "FASTRTPS_DEFAULT_PROFILES_FILE": None,
                "FASTDDS_DEFAULT_PROFILES_FILE": None, "SKIP_DEFAULT_XML_FILE": "1"}

    # -- faults -----------------------------------------------------------------------------
    def cut(self, host: str) -> None:
        """Take the host's link down at both ends (the processes on either side keep running)."""
        h = self.hosts[host]
        _ip("-n", h.netns, "link", "set", h.host_veth, "down")
        _ip("-n", self.hub, "link", "set", h.hub_veth, "down")

    def restore(self, host: str) -> None:
        h = self.hosts[host]
        _ip("-n", self.hub, "link", "set", h.hub_veth, "up")
        _ip("-n", h.netns, "link", "set", h.host_veth, "up")
        self._wait_until_up(h)

    def rate_limit(self, host: str, rate: str = "50mbit", burst: str = "256kb", latency: str = "50ms") -> None:
        """A token bucket on both ends of the host's link: `rate` each way."""
        h = self.hosts[host]
        for netns, dev in ((self.hub, h.hub_veth), (h.netns, h.host_veth)):
            _tc("-n", netns, "qdisc", "replace", "dev", dev, "root", "tbf", "rate", rate, "burst", burst,
                "latency", latency)

    def qdisc(self, host: str) -> str:
        h = self.hosts[host]
        return subprocess.run(["tc", "-n", self.hub, "-s", "qdisc", "show", "dev", h.hub_veth],
                              capture_output=True, text=True, timeout=30).stdout

    def hub_bytes(self, host: str) -> tuple[int, int]:
        """(received, sent) bytes on the hub's end of the host's link."""
        h = self.hosts[host]

        def counter(kind: str) -> int:
            done = _ip("netns", "exec", self.hub, "cat", f"/sys/class/net/{h.hub_veth}/statistics/{kind}_bytes")
            return int(done.stdout)

        return counter("rx"), counter("tx")


def fleet_on_network(log_dir: Path, hosts: list[str]):
    """For a test fixture (`yield from`): a Fleet logging to `log_dir` and a built Topology of `hosts`; the
    test is skipped where namespaces cannot be made, and the processes stop before the namespaces go."""
    import pytest
    from fleet import Fleet

    reason = unavailable_reason()
    if reason:
        pytest.skip(f"cannot build the test's network: {reason}")
    fleet = Fleet(log_dir)
    net = Topology(hosts).build()
    try:
        yield fleet, net
    finally:
        try:
            fleet.close()  # the processes first: a namespace with a process inside outlives its name
        finally:
            net.close()


def remove_stale() -> None:
    """Delete topologies of earlier runs whose process is gone."""
    listed = _ip("netns", "list", check=False).stdout
    for line in listed.splitlines():
        name = line.split()[0] if line.split() else ""
        match = re.fullmatch(rf"{PREFIX}(\d+)-[a-z0-9]+", name)
        if match and not Path(f"/proc/{match.group(1)}").exists():
            _ip("netns", "del", name, check=False)


def shared_memory_segments(pid: int) -> list[str]:
    """The Fast DDS shared-memory files a process has mapped (none for a UDP-only participant)."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return []
    return sorted({line.split()[-1] for line in maps.splitlines() if "/dev/shm/fast" in line})
