"""Clean shutdown: the sim node (both modes), the demo recorder, the robot client and the aggregator
exit 0 on SIGINT and SIGTERM at any moment of their work, and nothing in their logs (stdout and
stderr, where Python prints a traceback and rclpy an unretrieved task's exception) looks like a crash.
Each is stopped mid-work STOPS times, at random moments, alternating the two signals."""

from __future__ import annotations

import random
import signal
import time

import pytest

from flame_bringup.processes import resolve_executable, ros_params

STOPS = 10
SIGNALS = (signal.SIGINT, signal.SIGTERM)
CRASH_SIGNS = ("Traceback", "never retrieved", "Exception", "RCLError", "Segmentation fault", "terminate called",
               "Aborted", "a callback failed")


def _stopped_cleanly(process, signum) -> None:
    process.popen.send_signal(signum)
    code = process.wait(timeout=30)
    log = process.log
    assert code == 0, f"{process.name}: exit {code} on {signal.Signals(signum).name}:\n{log[-3000:]}"
    signs = [sign for sign in CRASH_SIGNS if sign in log]
    assert not signs, f"{process.name}: {signs} after {signal.Signals(signum).name}:\n{log[-3000:]}"


def _sim(fleet, name: str, namespace: str, **params):
    return fleet.start(name, [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r",
                              f"__ns:={namespace}", *ros_params(task="close_box", image_size=64, **params)])


def _catches_sigterm(pid: int) -> bool:
    """Whether the process handles SIGTERM: Python does not by default, flame_transport.executable does from
    its first line."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


@pytest.mark.parametrize("package, executable", [("flame_server", "aggregator"), ("flame_sim", "sim_node")])
def test_a_node_stopped_while_it_starts_exits_quietly(fleet, package, executable):
    # Its modules take seconds to import; a stop then must not end in a KeyboardInterrupt traceback. The
    # delays count from the executable's first line: before it, the interpreter and setuptools' entry script
    # start up (0.1 s on a quiet machine, over 0.3 s on a loaded one), which no code of ours can guard.
    for k, (signum, delay) in enumerate(zip(SIGNALS * 2, (0.0, 0.3, 1.0, 2.0))):
        node = fleet.start(f"{executable}_{k}", [str(resolve_executable(package, executable))])
        deadline = time.monotonic() + 30
        while not _catches_sigterm(node.popen.pid):
            assert time.monotonic() < deadline and node.popen.poll() is None, node.log[-3000:]
            time.sleep(0.005)
        time.sleep(delay)
        _stopped_cleanly(node, signum)


@pytest.mark.timeout(300)
def test_an_aggregator_waiting_for_robots_stops_cleanly(fleet, tmp_path):
    # Its main thread waits in the ServerApp while the executor's threads serve timers: rclpy's
    # executor shutdown used to leave a task failing on the destroyed node, printed as "never retrieved".
    rng = random.Random(4)
    for k, signum in enumerate(SIGNALS * 2):
        aggregator = fleet.toy_aggregator(tmp_path / f"run_{k}", name=f"aggregator_{k}", min_clients=2)
        aggregator.wait_for_log("waiting for 2 client(s)", timeout=120)
        time.sleep(rng.uniform(0.0, 3.0))
        _stopped_cleanly(aggregator, signum)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_realtime_sim_node_stops_cleanly_while_it_steps(fleet):
    rng = random.Random(1)
    for k in range(STOPS):
        sim = _sim(fleet, f"sim_{k}", f"/rt_{k}", env_id=k, mode="realtime")
        sim.wait_for_log("commands on", timeout=120)
        time.sleep(rng.uniform(0.0, 1.0))  # its timer steps and publishes at the control rate
        _stopped_cleanly(sim, SIGNALS[k % 2])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_lockstep_sim_node_and_its_recorder_stop_cleanly_mid_recording(fleet, tmp_path):
    rng = random.Random(2)
    recorder_exe = str(resolve_executable("flame_client", "demo_recorder"))
    for k in range(STOPS):
        namespace = f"/ls_{k}"
        sim = _sim(fleet, f"sim_{k}", namespace, env_id=k, mode="lockstep")
        sim.wait_for_log("commands on", timeout=120)
        recorder = fleet.start(f"recorder_{k}", [recorder_exe, "--ros-args", "-r", f"__ns:={namespace}",
                                                 *ros_params(task="close_box", env_ids=[k], demos=10,
                                                             bag_root=str(tmp_path / "bags"))])
        recorder.wait_for_log(f"close_box env {k}: recording 10 demonstration(s)", timeout=120)
        time.sleep(rng.uniform(0.0, 2.0))  # the expert steps the robot meanwhile
        # Either may go first: a robot that vanishes under its driver, a driver that stops mid-episode.
        first, second = (sim, recorder) if k % 2 else (recorder, sim)
        _stopped_cleanly(first, SIGNALS[k % 2])
        _stopped_cleanly(second, SIGNALS[(k + 1) % 2])
    # Nothing half-written is left where it would be trained on.
    for episode in (tmp_path / "bags").glob("close_box/env_*/episode_*"):
        assert (episode / "metadata.yaml").is_file(), episode


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_robot_clients_and_the_aggregator_stop_cleanly_mid_round(fleet, tmp_path):
    rng = random.Random(3)
    for k in range(STOPS):
        aggregator = fleet.toy_aggregator(tmp_path / f"run_{k}", name=f"aggregator_{k}", num_rounds=100,
                                          min_clients=2)
        robots = [fleet.client(f"robot_{i}", partition=i, node_config="train-delay=0.3", name=f"robot_{i}_{k}")
                  for i in range(2)]
        aggregator.wait_for_log("round 1/100 done", timeout=120)
        time.sleep(rng.uniform(0.0, 1.0))  # instructions in flight, replies being aggregated
        _stopped_cleanly(robots[0], SIGNALS[k % 2])
        time.sleep(rng.uniform(0.0, 0.5))
        _stopped_cleanly(aggregator, SIGNALS[(k + 1) % 2])
        _stopped_cleanly(robots[1], SIGNALS[k % 2])
