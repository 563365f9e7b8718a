"""Start real aggregator and robot-client processes for tests, each on its own DDS domain."""

from __future__ import annotations

import itertools
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from flame_bringup.processes import resolve_executable, ros_params

TESTS_DIR = Path(__file__).resolve().parent
TOY_MODEL = "flame_client.apps.toy:make_model"
_domains = itertools.count(random.Random(os.getpid()).randrange(1, 90))


def _domains_in_use() -> set[str]:
    """The ROS domains of the live processes we may read: a fleet left by a killed test session (its processes run
    in their own sessions, so they outlive it) or a suite beside this one would hear ours, and we theirs."""
    domains = set()
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            for entry in environ.read_bytes().split(b"\0"):
                if entry.startswith(b"ROS_DOMAIN_ID="):
                    domains.add(entry.split(b"=", 1)[1].decode(errors="replace"))
        except OSError:  # ended while we looked, or not ours to read
            continue
    return domains


def _free_domain() -> str:
    in_use = _domains_in_use()
    for _ in range(100):
        domain = str(next(_domains) % 100 + 1)
        if domain not in in_use:
            return domain
    raise RuntimeError(f"every test domain 1-100 is in use by a live process ({len(in_use)} domains seen)")


class Process:
    def __init__(self, name: str, argv: list[str], env: dict, log_dir: Path):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "wb")
        self.popen = subprocess.Popen(argv, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, start_new_session=True)

    @property
    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        try:
            code = self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.kill(self.popen.pid, signal.SIGUSR1)  # a FLAME node prints every thread's stack (node_runner)
            time.sleep(1.0)
            raise AssertionError(f"{self.name} still running after {timeout} s; log:\n{self.log[-6000:]}") from None
        self._report_crash()
        return code

    def _report_crash(self) -> None:
        """A process that crashed (faulthandler's report in its log) has the report shown with the test's failure:
        the crashing thread comes first in it, and the log's tail that assertions quote may have cut it off."""
        log = self.log
        start = log.find("Fatal Python error")
        if start >= 0:
            print(f"{self.name} crashed (exit {self.popen.returncode}); its fatal error report:\n"
                  f"{log[start:start + 8000]}", file=sys.stderr)

    def wait_for_log(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log:
                return
            if self.popen.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"'{text}' not in the log of {self.name}:\n{self.log[-4000:]}")

    def kill(self, sig=signal.SIGKILL) -> None:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, sig)

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.kill(signal.SIGINT)
            try:
                self.popen.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.kill(signal.SIGKILL)
                self.popen.wait()
        self._log.close()


class Fleet:
    """An aggregator and robot clients as separate processes on a private DDS domain."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        # FLAME_TEST_DOMAIN puts every fleet of this session on that one domain, e.g. one above 100, away
        # from a whole suite running beside it on this machine (a session's fleets run one at a time).
        domain = os.environ.get("FLAME_TEST_DOMAIN") or _free_domain()
        self.env.update(ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                        PYTHONPATH=os.pathsep.join([str(TESTS_DIR), self.env.get("PYTHONPATH", "")]),
                        PYTHONUNBUFFERED="1")
        self.processes: list[Process] = []
        self.keys: Path | None = None  # once set (authenticate), every node starts with its keys

    def authenticate(self, robots: list[str], keys: Path | None = None) -> Path:
        """Keys for the aggregator and `robots` (`./flame keys generate`); later nodes use them."""
        from flame_transport.trust import generate_keys

        self.keys = keys or self.log_dir / "keys"
        generate_keys(self.keys, robots)
        return self.keys

    def _aggregator_keys(self) -> dict:
        from flame_transport.trust import aggregator_parameters

        return {} if self.keys is None else aggregator_parameters(self.keys)

    def _robot_keys(self, client_id: str) -> dict:
        from flame_transport.trust import robot_parameters

        return {} if self.keys is None else robot_parameters(self.keys, client_id)

    def start(self, name: str, argv: list[str], netns: str | None = None, env: dict | None = None) -> Process:
        """`netns`: run inside that network namespace (`ip netns exec`, tests/netns.py); `env`: overrides
        of the fleet's environment for this process alone (None removes a variable)."""
        env = {k: v for k, v in {**self.env, **(env or {})}.items() if v is not None}
        process = Process(name, ["ip", "netns", "exec", netns, *argv] if netns else argv, env, self.log_dir)
        self.processes.append(process)
        return process

    def aggregator(self, name: str = "aggregator", *, netns: str | None = None, env: dict | None = None,
                   **params) -> Process:
        exe = str(resolve_executable("flame_server", "aggregator"))
        return self.start(name, [exe, "--ros-args", *ros_params(**{**self._aggregator_keys(), **params})],
                          netns=netns, env=env)

    def toy_aggregator(self, run_dir: Path, name: str = "aggregator", *, netns: str | None = None,
                       env: dict | None = None, **params) -> Process:
        """An aggregator running the FLAME ServerApp on the toy model (two FedAvg rounds, two robots)."""
        params = {"strategy": "fedavg", "num_rounds": 2, "min_clients": 2, "model": TOY_MODEL,
                  "run_dir": str(run_dir), **params}
        return self.aggregator(name, netns=netns, env=env, **params)

    def client(self, client_id: str, client_app: str = "flame_client.apps.toy:app", partition: int = 0,
               node_config: str = "", script: Path | None = None, name: str | None = None,
               namespace: str | None = None, netns: str | None = None, env: dict | None = None,
               **params) -> Process:
        config = " ".join(filter(None, [f"partition-id={partition}", node_config]))
        argv = ([sys.executable, str(script)] if script else
                [str(resolve_executable("flame_client", "robot_client"))])
        params = {**self._robot_keys(client_id), **params}
        return self.start(name or client_id, [*argv, "--ros-args", "-r", f"__ns:={namespace or '/' + client_id}",
                                              *ros_params(client_id=client_id, client_app=client_app,
                                                          node_config=config, **params)],
                          netns=netns, env=env)

    def fleet_host(self, name: str, count: int = 0, first: int = 0, client_app: str = "flame_client.apps.toy:app",
                   node_config: str = "partition-id={i}", robots: dict[str, int] | None = None,
                   netns: str | None = None, env: dict | None = None, **params) -> Process:
        """A fleet host (flame_client.fleet) in one process: `count` robots robot_{first}…, or `robots`
        (client id -> data partition, each with `node_config` added)."""
        exe = str(resolve_executable("flame_client", "fleet"))
        params = {**self._robot_keys("{client_id}"), "client_app": client_app, **params}
        if robots is None:
            params.update(client_id="robot_{i}", first=first, count=count, node_config=node_config)
        else:
            robots_file = self.log_dir / f"{name}.yaml"
            robots_file.write_text(yaml.safe_dump({"robots": [
                {"client_id": c, "node_config": f"partition-id={p} {node_config}"} for c, p in robots.items()]}))
            params["robots_file"] = str(robots_file)
        return self.start(name, [exe, "--ros-args", "-r", f"__node:={name}", *ros_params(**params)],
                          netns=netns, env=env)

    def rogue(self, mode: str, *args: str) -> Process:
        """A lying peer on this fleet's domain (tests/rogue_peer.py says what each mode does)."""
        return self.start(f"rogue_{mode}", [sys.executable, str(TESTS_DIR / "rogue_peer.py"), mode, *args])

    def close(self) -> None:
        for process in self.processes:
            process.stop()


def assert_forged_updates_dropped(rogue: Process, aggregator: Process, robot: str = "robot_1") -> None:
    """A rogue forging on `robot`'s update topic (rogue_peer.py updates) saw its updates, and the aggregator
    dropped the forgeries, naming why. They come after the robot's own was taken; the checks a forgery racing
    it meets are tests/test_update_inbox.py's."""
    assert f"forged an update of {robot}" in rogue.log, "the rogue never saw an update"
    dropped = re.findall(rf"dropped an update on /{robot}/\S+: (.*)", aggregator.log)
    for reason in ("malformed update", "it answers no pending instruction"):
        assert any(re.search(reason, d) for d in dropped), (reason, dropped)


def train_replies(run_dir: Path, server_round: int):
    """Who answered a round's train instructions, and how: client id -> ReplyRecord."""
    from flame_server.run_records import RoundRecord

    return RoundRecord.load(RoundRecord.path(run_dir, server_round)).train_replies()
