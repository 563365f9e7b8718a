"""Flower's own deployment engine on this machine, as a Flower user runs it: one SuperLink and N
SuperNodes (insecure, loopback), and the benchmark's Flower App submitted with `flwr run`.

The baseline `./flame bench transport` puts FLAME-ROS beside: the same ServerApp logic and ClientApp
(flame_bringup.flower_engine_app, flame_client.apps.toy) and the same payload. Nothing is installed at
run time (`--disable-runtime-dependency-installation`: the app's code is this workspace's, on the
path of every process the engine starts), and the Flower configuration lives in a folder of the
benchmark's own (FLWR_HOME), never the user's.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

from flame_bringup.processes import stop_all

APP_PYPROJECT = """[project]
name = "flame-transport-bench"
version = "1.0.0"
description = "FLAME-ROS's transport benchmark under Flower's deployment engine"
license = "Apache-2.0"
dependencies = []

[tool.flwr.app]
publisher = "flame-ros"

[tool.flwr.app.components]
serverapp = "flame_bringup.flower_engine_app:app"
clientapp = "flame_client.apps.toy:app"

[tool.flwr.app.config]
clients = 1
rounds = 1
out = "rounds.json"
"""
CONNECTION = "bench"
READY_TIMEOUT_S = 120.0
ACTIVATED = "[Fleet.ActivateNode] Activated"  # what the SuperLink logs as each SuperNode joins


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FlowerDeployment:
    def __init__(self, clients: int, work: Path, env: dict):
        self.clients, self.work = clients, work
        self.app_dir, home, logs = work / "app", work / "flwr_home", work / "logs"
        for folder in (self.app_dir, home, logs):
            folder.mkdir(parents=True, exist_ok=True)
        (self.app_dir / "pyproject.toml").write_text(APP_PYPROJECT)
        port = _free_port()
        (home / "config.toml").write_text(f'[superlink]\ndefault = "{CONNECTION}"\n\n[superlink.{CONNECTION}]\n'
                                          f'address = "127.0.0.1:{port}"\ninsecure = true\n')
        self.env = {**env, "FLWR_HOME": str(home), "FLWR_DISABLE_UPDATE_CHECK": "1"}
        self.processes: list[subprocess.Popen] = []
        self._logs = logs
        try:
            self._start("superlink", ["flower-superlink", "--insecure", "--disable-runtime-dependency-installation",
                                      "--host", "127.0.0.1", "--port", str(port)])
            self._wait_for(port, "the SuperLink")
            for i in range(clients):
                self._start(f"supernode_{i}", ["flower-supernode", "--insecure", "--superlink", f"127.0.0.1:{port}",
                                               "--port", str(_free_port()), "--node-config", f"partition-id={i}"])
            self._wait_for_supernodes()
        except BaseException:
            self.close()
            raise

    def _start(self, name: str, command: list[str]) -> None:
        with open(self._logs / f"{name}.log", "wb") as log:
            self.processes.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                                   stdin=subprocess.DEVNULL, env=self.env, start_new_session=True))

    def _wait_for(self, port: int, what: str) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if any(p.poll() is not None for p in self.processes):
                raise RuntimeError(f"{what} exited at start-up (logs in {self._logs})")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return
            except OSError:
                time.sleep(0.2)
        raise RuntimeError(f"{what} did not listen on port {port} within {READY_TIMEOUT_S:g} s (logs in {self._logs})")

    def _wait_for_supernodes(self) -> None:
        """Until every SuperNode has joined (the SuperLink logs each activation), so that no round waits
        for a late one."""
        log, deadline = self._logs / "superlink.log", time.monotonic() + READY_TIMEOUT_S + self.clients
        while log.read_text(errors="replace").count(ACTIVATED) < self.clients:
            if time.monotonic() > deadline:
                raise RuntimeError(f"not all {self.clients} SuperNodes joined within the wait (logs in {self._logs})")
            if any(p.poll() is not None for p in self.processes):
                raise RuntimeError(f"a Flower process exited at start-up (logs in {self._logs})")
            time.sleep(0.2)

    def run_rounds(self, rounds: int, timeout_s: float) -> list[float]:
        """Submit the app for `rounds` FedAvg rounds over every SuperNode; each round's wall time, as the
        ServerApp measured it (the engine's start-up and the ServerApp's imports are not in it)."""
        out = self.work / f"rounds_{time.monotonic_ns()}.json"
        config = f"clients={self.clients} rounds={rounds} out={json.dumps(str(out))}"
        with open(self._logs / "flwr_run.log", "ab") as log:
            done = subprocess.run(["flwr", "run", ".", CONNECTION, "--stream", "--run-config", config],
                                  cwd=self.app_dir, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, timeout=timeout_s, check=False)
        if not out.exists():
            raise RuntimeError(f"the Flower run ended (exit {done.returncode}) without its round times; "
                               f"logs in {self._logs}")
        return json.loads(out.read_text())["round_s"]

    def close(self) -> None:
        stop_all(self.processes, timeout=10)
