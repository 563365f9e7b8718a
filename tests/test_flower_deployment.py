"""The transport benchmark's baseline: Flower's own deployment engine (a real SuperLink and SuperNodes,
the benchmark's Flower App submitted with `flwr run`) runs the benchmark's FedAvg rounds over every
SuperNode and hands back each round's time; and stops every process it started."""

import contextlib
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest
from fleet import Fleet

from flame_bringup.flower_deployment import FlowerDeployment


@pytest.mark.slow
def test_flowers_deployment_engine_runs_the_benchmarks_rounds_and_stops_cleanly(tmp_path):
    deployment = FlowerDeployment(2, tmp_path, dict(os.environ))
    try:
        rounds = deployment.run_rounds(2, timeout_s=240)
        assert len(rounds) == 2 and all(0 < t < 240 for t in rounds)
        superlink_log = (tmp_path / "logs" / "superlink.log").read_text(errors="replace")
        # Every round reached both SuperNodes: FedAvg waited for min_train_nodes=2 and got 2 results.
        assert "Received 2 results and 0 failures" in (tmp_path / "logs" / "flwr_run.log").read_text(errors="replace")
        assert superlink_log.count("Activated") >= 2
    finally:
        deployment.close()
    assert all(p.poll() is not None for p in deployment.processes)


@pytest.mark.slow
def test_the_transport_benchmark_runs_flowers_engine_beside_robots_in_fleet_hosts():
    """The benchmark's one command, every part, with the rounds' robots in a fleet host: part 4's FLAME-ROS
    rounds sample 4 of the fleet's 6 robots, more than its 3 processes, and finish beside Flower's rounds."""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, ROS_DOMAIN_ID=os.environ.get("FLAME_TEST_DOMAIN", "78"))
    bench = subprocess.Popen([str(root / "flame"), "bench", "transport", "--clients", "6", "--repeats", "1",
                              "--flower-clients", "4", "--robots-per-host", "4"], cwd=root, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = bench.communicate(timeout=900)
    finally:
        if bench.poll() is None:  # interrupted, it stops the robots and SuperNodes it started
            os.killpg(bench.pid, signal.SIGINT)
            try:
                bench.communicate(timeout=60)
            finally:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(bench.pid, signal.SIGKILL)
    done = subprocess.CompletedProcess(bench.args, bench.returncode, stdout, stderr)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ratio = re.search(r"4 clients: round, FLAME-ROS / Flower deployment / raw TCP\s+([\d.]+) s /\s+([\d.]+) s",
                      done.stdout)
    assert ratio, done.stdout[-3000:]
    assert float(ratio.group(1)) > 0 and float(ratio.group(2)) > 0
    assert "6/6 updates aggregated" in done.stdout


@pytest.mark.slow
def test_the_transport_benchmark_refuses_robots_it_did_not_start(tmp_path):
    """A robot of another fleet on the benchmark's domain, joining whenever it is up, would take part in the
    rounds and skew them: the benchmark stops, naming the domain, instead of measuring it."""
    root = Path(__file__).resolve().parents[1]
    fleet = Fleet(tmp_path / "logs")
    try:
        fleet.client("stranger")
        done = subprocess.run([str(root / "flame"), "bench", "transport", "--clients", "2", "--repeats", "1",
                               "--flower-clients"], cwd=root, env=dict(fleet.env), capture_output=True, text=True,
                              timeout=600)
    finally:
        fleet.close()
    assert done.returncode != 0
    assert re.search(r"robots joined where it started \d: another fleet is on ROS domain "
                     + fleet.env["ROS_DOMAIN_ID"], done.stderr), done.stdout[-2000:] + done.stderr[-2000:]
