"""Faults and lying peers, with real processes: the fleet shrugs them off and the run completes.

Each test names the fault; docs/ARCHITECTURE.md ("Faults") says what happens for each."""

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fleet import train_replies

from flame_client.apps import toy
from flame_learning.policy import make_policy, weight_bytes
from flame_server.run_records import RoundRecord, RunSummary, load_model, load_rounds
from flame_transport import dds_shared_memory
from flame_transport.dds_shared_memory import segment_env


@pytest.mark.slow
@pytest.mark.parametrize("authenticated", [False, True], ids=["open", "authenticated"])
def test_a_robot_restarting_mid_instruction_is_replaced_and_the_run_goes_on(fleet, tmp_path, authenticated):
    # A long heartbeat timeout: the restart, not silence, must be what frees the round.
    rounds = 5
    if authenticated:  # the restarted process proves it holds robot_2's key
        fleet.authenticate(["robot_0", "robot_1", "robot_2"])
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=rounds, min_clients=3, round_timeout=120.0,
                                heartbeat_timeout=60.0)
    fleet.client("robot_0", partition=0, node_config="train-delay=0.5")
    fleet.client("robot_1", partition=1, node_config="train-delay=0.5")
    victim = fleet.client("robot_2", partition=2, node_config="train-delay=3.0")
    aggregator.wait_for_log("configure_train: Sampled 3 nodes", timeout=60)
    time.sleep(1.0)  # robot_2 is inside its 3-second training
    victim.kill()
    victim.popen.wait()
    restarted = time.monotonic()
    fleet.client("robot_2", partition=2, node_config="train-delay=0.5")
    assert aggregator.wait(timeout=90) == 0, aggregator.log[-3000:]
    assert time.monotonic() - restarted < 60, "the round waited for the lost instruction"
    ledgers = [train_replies(tmp_path / "run", r) for r in range(1, rounds + 1)]
    lost = [r for r, replies in enumerate(ledgers, 1) if not replies["robot_2"].accepted]
    assert lost and ("restarted (registered again) while serving the instruction"
                     in ledgers[lost[0] - 1]["robot_2"].reason)
    assert all(replies["robot_0"].accepted and replies["robot_1"].accepted for replies in ledgers)
    assert ledgers[-1]["robot_2"].accepted, "the restarted robot never took part again"
    assert "re-registered 'robot_2' (restarted)" in aggregator.log
    assert "a callback failed" not in aggregator.log


@pytest.mark.slow
def test_malformed_and_repeated_registrations_are_refused_and_the_aggregator_serves_on(fleet, tmp_path):
    aggregator = fleet.toy_aggregator(tmp_path / "run", max_num_examples=1000)
    peer = fleet.rogue("registrations")
    assert peer.wait(timeout=120) == 0, peer.log[-3000:]
    answers = dict(line.split(": ", 1) for line in peer.log.splitlines() if ": accepted=" in line)
    assert answers["bad action name"].startswith("accepted=False") and "not a valid ROS action name" in \
        answers["bad action name"]
    assert "client_id holds 100000 characters (at most 256)" in answers["huge client id"]
    assert "declares 1000000000000000 samples; at most 1000" in answers["absurd samples"]
    assert answers["empty id"].startswith("accepted=False")
    assert all(answers[f"repeat {i}"].startswith("accepted=True") for i in range(30))
    assert "is registered with instruction action /rogue_e/instruction" in answers["moved"]
    assert "x" * 400 not in aggregator.log  # the 100 kB id is never echoed
    assert all(answers[f"flood {i}"].startswith("accepted=False") for i in range(100))
    assert aggregator.log.count("refused a registration") < 20, "each refusal logged: a flood floods the log"
    aggregator.wait_for_log("more like it in the last", timeout=15)  # what was held back is counted
    assert "\n[FATAL] [aggregator]: forged" not in aggregator.log and "\x1b[2J" not in aggregator.log
    assert "'evil\\n[FATAL] [aggregator]: forged\\x1b[2J' declares" in aggregator.log  # escaped, as sent
    # Meanwhile the aggregator still serves: an honest fleet joins and the run completes.
    fleet.client("robot_0", partition=0)
    fleet.client("robot_1", partition=1)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert all(r.accepted for r in train_replies(tmp_path / "run", 2).values() if r.client_id.startswith("robot"))
    assert "a callback failed" not in aggregator.log


@pytest.mark.slow
def test_a_burst_of_registrations_is_answered_in_full_and_the_run_goes_on(fleet, tmp_path):
    """500 at once: each answered, none sampled (they run no instruction server), the honest run completes."""
    aggregator = fleet.toy_aggregator(tmp_path / "run")
    peer = fleet.rogue("burst")
    assert peer.wait(timeout=180) == 0, peer.log[-3000:]
    assert "burst: 500 of 500 answered, 500 accepted" in peer.log, peer.log[-2000:]
    fleet.client("robot_0", partition=0)
    fleet.client("robot_1", partition=1)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert sorted(train_replies(tmp_path / "run", 2)) == ["robot_0", "robot_1"]


@pytest.mark.slow
def test_poisoned_global_models_are_refused_and_the_robots_keep_serving(fleet, tmp_path):
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=3)
    robots = [fleet.client(f"robot_{i}", partition=i, node_config="train-delay=0.5") for i in range(2)]
    peer = fleet.rogue("models")
    assert peer.wait(timeout=120) == 0, peer.log[-3000:]
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    for robot in robots:
        assert robot.popen.poll() is None, f"{robot.name} died:\n{robot.log[-3000:]}"
        assert "refused a global model from the model topic" in robot.log
        assert "at most 32 dimensions" in robot.log and "unsupported dtype" in robot.log
        refusals = robot.log.count("refused a global model")
        assert refusals < 15, f"{refusals} log lines for the 69 poisoned models: refusals must be throttled"
    for r in (1, 2, 3):
        assert sorted(c for c, reply in train_replies(tmp_path / "run", r).items() if reply.accepted) == \
            ["robot_0", "robot_1"]


def test_robots_register_again_with_a_restarted_aggregator(fleet, tmp_path):
    first = fleet.toy_aggregator(tmp_path / "first", num_rounds=1)
    robots = [fleet.client(f"robot_{i}", partition=i) for i in range(2)]
    assert first.wait(timeout=120) == 0, first.log[-3000:]
    fleet.processes.remove(first)
    first.stop()
    second = fleet.toy_aggregator(tmp_path / "second", num_rounds=1)
    assert second.wait(timeout=120) == 0, second.log[-3000:]
    for robot in robots:
        assert "restarted (epoch" in robot.log and robot.log.count("registered with /aggregator") == 2
    np.testing.assert_allclose(load_model(tmp_path / "second", 1)["0.weight"].numpy(),
                               load_model(tmp_path / "first", 1)["0.weight"].numpy(), rtol=1e-6)


@pytest.mark.slow
def test_sigterm_stops_an_aggregator_waiting_for_robots_and_a_robot(fleet, tmp_path):
    aggregator = fleet.toy_aggregator(tmp_path / "run", min_clients=3)
    robot = fleet.client("robot_0", partition=0)
    aggregator.wait_for_log("waiting for 3 client(s)", timeout=60)
    robot.wait_for_log("registered with /aggregator", timeout=60)
    for process in (aggregator, robot):
        started = time.monotonic()
        process.popen.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0, process.log[-2000:]
        assert time.monotonic() - started < 5
    assert "SIGTERM: stopping before its job finished" in aggregator.log


@pytest.mark.slow
def test_a_sim_node_names_bad_input_without_echoing_it(fleet, tmp_path):
    from flame_bringup.processes import resolve_executable, ros_params

    sim = fleet.start("sim", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r", "__ns:=/r",
                              *ros_params(task="slide_block_to_target", env_id=0)])
    sim.wait_for_log("commands on /r/forward_velocity_controller/commands", timeout=60)
    script = ("import rclpy, time; from std_msgs.msg import Float64MultiArray; rclpy.init(); "
              "n = rclpy.create_node('flood', namespace='/r'); "
              "p = n.create_publisher(Float64MultiArray, 'forward_velocity_controller/commands', 10); "
              "t = time.monotonic() + 30\n"
              "while p.get_subscription_count() < 1 and time.monotonic() < t: time.sleep(0.1)\n"
              "p.publish(Float64MultiArray(data=[0.5] * 2_000_000)); time.sleep(2)")
    done = subprocess.run([sys.executable, "-c", script], env=fleet.env, capture_output=True, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]
    sim.wait_for_log("ignored velocity command of 2000000 value(s)", timeout=30)
    assert len(sim.log) < 20_000 and sim.popen.poll() is None


@pytest.mark.slow
def test_an_aggregator_killed_between_and_within_rounds_resumes_to_the_same_weights(fleet, tmp_path):
    """FedAdam carries server-optimiser moments from round to round: a resume must restore them."""
    params = dict(strategy="fedadam", num_rounds=5, min_clients=3, round_timeout=60.0)
    for i in range(3):
        fleet.client(f"robot_{i}", partition=i, node_config="train-delay=0.3")
    reference = fleet.toy_aggregator(tmp_path / "reference", name="reference", **params)
    assert reference.wait(timeout=120) == 0, reference.log[-3000:]

    run = tmp_path / "killed"
    first = fleet.toy_aggregator(run, name="first", **params)
    deadline = time.monotonic() + 90
    while not RoundRecord.path(run, 2).exists():
        assert time.monotonic() < deadline and first.popen.poll() is None, first.log[-3000:]
        time.sleep(0.05)
    first.kill()  # between rounds
    first.popen.wait()
    second = fleet.toy_aggregator(run, name="second", **params)
    second.wait_for_log("resuming the run", timeout=60)
    second.wait_for_log("configure_train: Sampled 3 nodes", timeout=60)
    time.sleep(0.2)
    second.kill()  # within a round
    second.popen.wait()
    third = fleet.toy_aggregator(run, name="third", **params)
    assert third.wait(timeout=300) == 0, third.log[-3000:]  # rounds 2-3 from its resume; slow on a loaded machine
    assert "resuming the run" in third.log

    assert [r.round for r in load_rounds(run)] == list(range(6)) and RunSummary.load(run).num_rounds == 5
    assert len({r.run_id for r in load_rounds(run)} | {RunSummary.load(run).run_id}) == 1, "one run id throughout"
    expected, got = load_model(tmp_path / "reference", 5), load_model(run, 5)
    assert not np.allclose(got["0.weight"].numpy(), load_model(run, 0)["0.weight"].numpy())
    for name in expected:
        np.testing.assert_allclose(got[name].numpy(), expected[name].numpy(), rtol=1e-6, atol=1e-8)

    finished = fleet.toy_aggregator(run, name="finished", **params)
    assert finished.wait(timeout=60) == 2 and "holds a finished run; it is not overwritten" in finished.log
    other = fleet.toy_aggregator(tmp_path / "reference", name="other", **{**params, "num_rounds": 6})
    assert other.wait(timeout=60) == 2 and "holds another run (num_rounds: 5 there, 6 now)" in other.log


@pytest.mark.slow
def test_a_run_folder_with_rounds_but_nothing_to_resume_from_is_refused_unchanged_until_overwrite(fleet, tmp_path):
    run = tmp_path / "run"
    for i in range(2):
        fleet.client(f"robot_{i}", partition=i)
    first = fleet.toy_aggregator(run, name="first")
    assert first.wait(timeout=120) == 0, first.log[-3000:]
    (run / "summary.json").unlink()  # as if killed after its last round
    (run / "evaluation.json").unlink(missing_ok=True)
    resume = (run / "resume.pkl").read_bytes()
    checkpoint = (run / "round_002.pt").read_bytes()

    def refused(name: str, why: str) -> None:
        before = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
        started = fleet.toy_aggregator(run, name=name)
        assert started.wait(timeout=60) == 2, started.log[-3000:]
        assert why in started.log and "overwrite:=true" in started.log, started.log[-3000:]
        assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == before, "a refused start changed the folder"

    (run / "resume.pkl").unlink()
    refused("deleted", "holds rounds 1–2 but no resume.pkl to go on from")
    (run / "resume.pkl").write_bytes(resume[: len(resume) // 2])
    refused("truncated", "resume.pkl cannot be read back")
    (run / "resume.pkl").write_bytes(resume)
    (run / "round_002.pt").write_bytes(checkpoint[:100])
    refused("damaged", "round_002.pt, the model to resume from, cannot be read")

    orphan = run / ".round_002.json.k3j2.tmp"  # a writer killed mid-write
    orphan.write_bytes(b"{")
    again = fleet.toy_aggregator(run, name="again", overwrite=True)
    assert again.wait(timeout=120) == 0, again.log[-3000:]
    assert "overwrite: removed the run" in again.log and not orphan.exists()
    assert [r.round for r in load_rounds(run)] == [0, 1, 2] and RunSummary.load(run).num_rounds == 2
    assert torch.load(run / "round_002.pt", weights_only=True)


@pytest.mark.slow
def test_a_run_that_keeps_aggregating_fewer_updates_than_it_needs_fails_with_the_reason(fleet, tmp_path):
    """min_clients 2, and one of the two robots' every update is refused: the run must not quietly
    become a one-robot run."""
    run = tmp_path / "run"
    aggregator = fleet.toy_aggregator(run, num_rounds=6, max_short_rounds=2)
    fleet.client("robot_0", partition=0)
    fleet.client("robot_1", client_app="faulty_apps:empty_arrays_app", partition=1)
    assert aggregator.wait(timeout=120) == 1, aggregator.log[-3000:]
    assert "rounds 1, 2, 3 aggregated fewer than min_replies (2) updates, more than max_short_rounds (2)" \
        in aggregator.log
    records = load_rounds(run)
    assert [r.round for r in records] == [0, 1, 2, 3] and all(r.short_of_replies for r in records[1:])
    refused = records[1].train_replies()["robot_1"]
    assert not refused.accepted and "array record 'arrays' is empty; the global model has 4 array(s)" in refused.reason


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs: a disk that fills up (needs root, as CI has)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("mounting a tmpfs needs root")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.slow
def test_a_full_disk_stops_the_aggregator_with_one_line_and_the_run_goes_on_once_there_is_room(fleet, small_disk):
    run, filler = small_disk / "run", small_disk / "filler"
    run.mkdir()
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError:  # full
        pass
    finally:
        os.close(fd)
    full = fleet.toy_aggregator(run, name="full")
    assert full.wait(timeout=60) == 1, full.log[-3000:]
    assert f"no space left on the device for {run}/run.json" in full.log and "Traceback" not in full.log
    assert not list(run.glob(".*.tmp")), "a temporary file was left behind"
    filler.unlink()
    for i in range(2):
        fleet.client(f"robot_{i}", partition=i)
    roomy = fleet.toy_aggregator(run, name="roomy")
    assert roomy.wait(timeout=120) == 0, roomy.log[-3000:]


@pytest.mark.slow
def test_a_hung_client_app_is_left_behind_and_its_robot_serves_the_next_round(fleet, tmp_path):
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=3, min_clients=2, round_timeout=8.0,
                                heartbeat_timeout=60.0)
    fleet.client("robot_0", partition=0)
    hung = fleet.client("robot_1", client_app="faulty_apps:hang_once_app", partition=1)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    ledgers = [train_replies(tmp_path / "run", r) for r in (1, 2, 3)]
    assert not ledgers[0]["robot_1"].accepted and "no reply within the round timeout" in ledgers[0]["robot_1"].reason
    assert ledgers[0]["robot_1"].timeouts_in_a_row == 1
    # Still hanging in its worker, the ClientApp no longer ties up the robot.
    assert ledgers[1]["robot_1"].accepted and ledgers[2]["robot_1"].accepted
    assert ledgers[1]["robot_1"].round_trip_s < 8.0
    assert "left behind" in hung.log and hung.popen.poll() is None


@pytest.mark.slow
def test_a_run_in_which_no_round_aggregates_fails_loudly(fleet, tmp_path):
    """Bulyan needs 3 valid replies; with one robot's updates rejected every round aggregates nothing."""
    aggregator = fleet.toy_aggregator(tmp_path / "run", strategy="bulyan", num_rounds=2, min_clients=3)
    fleet.client("robot_0", partition=0)
    fleet.client("robot_1", partition=1)
    fleet.client("robot_nan", client_app="faulty_apps:nan_app", partition=2)
    assert aggregator.wait(timeout=120) == 1, aggregator.log[-3000:]
    assert "no round of 2 aggregated any update" in aggregator.log
    assert ("round 1: bulyan aggregated nothing (2 valid update(s)); the global model is unchanged: Bulyan with "
            "num_malicious_nodes=0 needs at least 3 (4f + 3) replies per round, but this round had only 2") \
        in aggregator.log
    record = RoundRecord.load(RoundRecord.path(tmp_path / "run", 1))
    assert not record.model_updated and record.updates_aggregated == 2


def _dds_files_of(pid: int) -> tuple[set[str], set[str]]:
    """The Fast DDS files in /dev/shm that a live process maps (its segment, its peers', its ports) and
    those it owns: the ones whose lock file it holds open, and those lock files."""
    mapped = {line.split("/dev/shm/", 1)[1].strip() for line in open(f"/proc/{pid}/maps")
              if "/dev/shm/fastrtps_" in line}
    locks = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except FileNotFoundError:  # closed while we looked
            continue
        if target.startswith("/dev/shm/fastrtps_"):
            locks.add(target.removeprefix("/dev/shm/"))
    return mapped | locks, locks | {lock.removesuffix("_el") for lock in locks}


def _owned_dds_files(robot, timeout: float = 60.0) -> set[str]:
    deadline = time.monotonic() + timeout
    while not _dds_files_of(robot.popen.pid)[1]:
        assert time.monotonic() < deadline, f"{robot.name} never opened a Fast DDS segment"
        time.sleep(0.2)
    time.sleep(1.0)  # every port it listens on opened
    return _dds_files_of(robot.popen.pid)[1]


def _inode(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except FileNotFoundError:
        return None


def test_what_killed_nodes_leave_in_shared_memory_is_cleaned_and_a_live_nodes_is_kept(fleet):
    """A node killed with no live peer to notice leaves its 281 MB Fast DDS segment in /dev/shm (RAM)."""
    robots = [fleet.client(f"robot_{i}", partition=i) for i in range(2)]
    dead = set().union(*(_owned_dds_files(robot) for robot in robots))
    for robot in robots:
        robot.kill()
    for robot in robots:
        robot.popen.wait()
    left = {name for name in dead if (dds_shared_memory.SHM / name).exists()}
    assert sum((dds_shared_memory.SHM / name).stat().st_blocks * 512 for name in left) > 100e6, left
    # The survivor must not clean at its own start here: this test does, by hand.
    survivor = fleet.client("robot_2", partition=2, env={"FLAME_DDS_STALE_AGE_S": "3600"})
    kept, _ = _dds_files_of(survivor.popen.pid)
    kept |= _owned_dds_files(survivor)

    later = time.time() + dds_shared_memory.MIN_AGE_S + 1
    stale = {path.name for path in dds_shared_memory.stale_files(now=later)}
    inodes = {name: _inode(dds_shared_memory.SHM / name) for name in stale}
    assert {name for name in left if "port" not in name} <= stale and not stale & kept
    newest = max(left, key=lambda name: (dds_shared_memory.SHM / name).stat().st_ctime)
    just_after = (dds_shared_memory.SHM / newest).stat().st_ctime + dds_shared_memory.MIN_AGE_S / 2
    assert newest not in {p.name for p in dds_shared_memory.stale_files(now=just_after)}, "younger than MIN_AGE_S: kept"
    done = dds_shared_memory.remove_stale_files(now=later)
    # Not a count of `stale`: it also holds other dead processes' files, which a FLAME process starting elsewhere on
    # the machine may clean first (seen beside a running grid: 14 of 20 removed here, the rest already gone).
    assert done.removed >= 1 and done.freed_bytes > 100e6
    # Gone, or made again under its name by a process starting meanwhile (a port number is reused; seen beside a grid).
    assert not [name for name in stale if _inode(dds_shared_memory.SHM / name) == inodes[name] is not None]
    assert all((dds_shared_memory.SHM / name).exists() for name in kept) and survivor.popen.poll() is None


_WRITER_AND_LISTENER = """
import fcntl, mmap, os, sys, time
maps = []
for name in sys.argv[2:]:
    with open(name, "r+b") as f:
        maps.append(mmap.mmap(f.fileno(), 0))  # a writer maps the ports it pushes into
listener_lock = os.open(sys.argv[1], os.O_RDONLY)
fcntl.flock(listener_lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a live listener holds its port's lock
print("ready", flush=True)
time.sleep(60)
"""


def test_a_starting_node_keeps_off_the_ports_whose_listener_died_while_a_live_writer_still_maps_them(tmp_path):
    """Fast DDS would take such a port over as a zombie and replace its segment under the writer, which goes on
    pushing into the old one: the restarted fleet host of the storm test below then never heard the aggregator."""
    orphaned, live, unmapped = (tmp_path / f"fastrtps_port{n}" for n in (7001, 7002, 7003))
    for segment in (orphaned, live, unmapped):
        segment.write_bytes(bytes(4096))
        Path(f"{segment}_el").touch()
    peer = subprocess.Popen([sys.executable, "-c", _WRITER_AND_LISTENER, f"{live}_el", str(orphaned), str(live)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout.readline().strip() == "ready"
        created = Path(f"{orphaned}_el").stat().st_ctime
        moment_after = created + dds_shared_memory.LOCK_MIN_AGE_S / 2
        too_young = dds_shared_memory.keep_off_orphaned_ports(tmp_path, now=moment_after)
        assert too_young == [], "a lock file a moment old may be one Fast DDS is about to lock"
        later = created + dds_shared_memory.LOCK_MIN_AGE_S + 1
        assert dds_shared_memory.keep_off_orphaned_ports(tmp_path, now=later) == [orphaned.name]
        # Fast DDS's zombie test and its reader's lock both flock the file: while we hold it, theirs fails.
        theirs = os.open(f"{orphaned}_el", os.O_RDONLY)
        with pytest.raises(BlockingIOError):
            fcntl.flock(theirs, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.close(theirs)
        assert dds_shared_memory.keep_off_orphaned_ports(tmp_path, now=later) == [], "held once, not twice"
        # The unmapped port is merely stale (the cleaner removes it); the held one is in use, so it stays.
        stale = {path.name for path in dds_shared_memory.stale_files(tmp_path, now=later + dds_shared_memory.MIN_AGE_S)}
        assert stale == {unmapped.name, f"{unmapped.name}_el"}
    finally:
        peer.kill()
        peer.wait()


def _own_segment_bytes(process) -> int:
    """The size of the segment a process writes its messages into (with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST,
    as in these fleets, it also holds a 0.5 MB one of Fast DDS's defaults)."""
    segments = [name for name in _owned_dds_files(process) if "port" not in name and not name.endswith("_el")]
    return max((dds_shared_memory.SHM / name).stat().st_size for name in segments)


@pytest.mark.slow
def test_segments_sized_to_what_the_fleet_sends_carry_its_models_exactly(fleet, tmp_path):
    """Fast DDS fills its whole segment when a process starts: 281 MB of RAM by the shipped profile, whatever
    the process sends. Told the size of the model, each process maps what its messages need, and rounds of
    the real 64 px policy (9.7 MB a message) go through them to the exact weights."""
    update = weight_bytes(make_policy(image_size=64))
    rounds, run = 2, tmp_path / "run"
    asked = {"aggregator": segment_env(update, in_flight=2), "robot": segment_env(update)}
    aggregator = fleet.toy_aggregator(run, num_rounds=rounds, model="flame_learning.policy:make_policy",
                                      model_args='{"image_size": 64}', env=asked["aggregator"])
    robots = [fleet.client(f"robot_{i}", partition=0, env=asked["robot"]) for i in range(2)]
    for process, env in [(aggregator, asked["aggregator"]), *((robot, asked["robot"]) for robot in robots)]:
        wanted = int(env[dds_shared_memory.SEGMENT_ENV]) * 2**20
        assert wanted < 64 * 2**20 and wanted <= _own_segment_bytes(process) < wanted * 1.1, process.name
    assert aggregator.wait(timeout=180) == 0, aggregator.log[-3000:]
    start, end = load_model(run, 0), load_model(run, rounds)
    for name in start:  # both robots step toward 1: FedAvg of the two is the same step
        if start[name].is_floating_point():
            expected = 1.0 + (start[name].numpy() - 1.0) * (1.0 - toy.LEARNING_RATE) ** rounds
            np.testing.assert_allclose(end[name].numpy(), expected, rtol=1e-5, atol=1e-6, err_msg=name)


def test_a_segment_size_that_is_not_one_stops_a_node_at_start_naming_it(fleet, tmp_path):
    for bad in ("lots", "0", "100000"):
        robot = fleet.client("robot_0", env={dds_shared_memory.SEGMENT_ENV: bad})
        assert robot.wait(timeout=30) == 2, robot.log[-2000:]
        assert f"{dds_shared_memory.SEGMENT_ENV}='{bad}': want a whole number of MB from 16 to 4096" in robot.log


def test_a_segment_size_yields_to_a_profile_of_the_users_own(fleet, tmp_path):
    own = tmp_path / "mine.xml"
    own.write_text(dds_shared_memory.shipped_profile().read_text())
    robot = fleet.client("robot_0", env={dds_shared_memory.SEGMENT_ENV: "16",
                                         dds_shared_memory.PROFILE_ENV: str(own)})
    robot.wait_for_log(f"FLAME_DDS_SEGMENT_MB not applied: FASTRTPS_DEFAULT_PROFILES_FILE is a profile of your "
                       f"own ({own})", timeout=30)
    assert _own_segment_bytes(robot) > 256 * 2**20  # the size of the profile it was given


def test_segment_sizes_grow_with_what_is_in_flight_within_bounds():
    mib = 2**20
    assert dds_shared_memory.segment_mb(0, 1) == dds_shared_memory.MIN_SEGMENT_MB
    assert dds_shared_memory.segment_mb(10 * mib, 1) == 25  # the update and one more, with headroom
    assert dds_shared_memory.segment_mb(10 * mib, 30) == 388  # a fleet host of 30 whose robots reply together
    assert dds_shared_memory.segment_mb(10_000 * mib, 1) == dds_shared_memory.MAX_SEGMENT_MB
    with pytest.raises(ValueError, match="at least one message"):
        dds_shared_memory.segment_mb(mib, 0)


def _replaced_ports_mapped_by(pid: int) -> list[str]:
    """Port segments a process still maps although their name now stands for another: it writes into orphans."""
    return sorted({line.split("/dev/shm/", 1)[1].strip() for line in open(f"/proc/{pid}/maps")
                   if "/dev/shm/fastrtps_port" in line and line.rstrip().endswith("(deleted)")})


_LISTENER_THAT_RECORDS = """
import fcntl, os, sys, time
from pathlib import Path
from flame_transport import dds_shared_memory
shm = Path(sys.argv[1])
locks = []
for port in sys.argv[2:]:  # what Fast DDS does for each port our participant listens on
    locks.append(os.open(shm / f"{port}_el", os.O_RDONLY | os.O_CREAT))
    fcntl.flock(locks[-1], fcntl.LOCK_EX | fcntl.LOCK_NB)
print(" ".join(dds_shared_memory.record_own_ports(shm)), flush=True)
time.sleep(60)
"""


def _flock_fails(path: Path) -> bool:
    theirs = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(theirs, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(theirs)


def test_a_starting_node_keeps_off_the_ports_of_a_node_killed_less_than_a_quarantine_ago(tmp_path):
    """Peers push into a dead participant's ports until its lease runs out, and Fast DDS makes and unmakes their
    segments (and mutexes) as they do: a node taking such a port meanwhile was left on an unlinked segment."""
    ports = ["fastrtps_port7005", "fastrtps_port10917"]
    robot = subprocess.Popen([sys.executable, "-c", _LISTENER_THAT_RECORDS, str(tmp_path), *ports],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert robot.stdout.readline().split() == sorted(ports), "it records the ports it listens on"
        assert dds_shared_memory.keep_off_quarantined_ports(tmp_path) == [], "alive: its own locks keep others off"
    finally:
        robot.kill()
        robot.wait()
    # Fast DDS removes lock files by name (a writer's zombie test does): the one we hold is made again.
    Path(tmp_path / f"{ports[0]}_el").unlink()
    taken = os.open(tmp_path / f"{ports[1]}_el", os.O_RDONLY)  # a live process has taken this one since
    fcntl.flock(taken, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        assert dds_shared_memory.keep_off_quarantined_ports(tmp_path) == [ports[0]]
    finally:
        os.close(taken)
    assert _flock_fails(tmp_path / f"{ports[0]}_el"), "Fast DDS's own lock on a port we keep off fails"
    assert dds_shared_memory.keep_off_quarantined_ports(tmp_path) == [ports[1]], "freed again: now ours"
    (record,) = tmp_path.glob("flame_ports_*.dead")  # the death is dated by the first node that saw it
    later = record.stat().st_ctime + dds_shared_memory.QUARANTINE_S
    assert dds_shared_memory.keep_off_quarantined_ports(tmp_path, now=later) == [] and not record.exists()


def test_a_port_record_naming_anything_but_ports_keeps_off_only_its_ports(tmp_path):
    """Any process of ours may write one: a name outside /dev/shm's port files is never opened, let alone made."""
    (tmp_path / "flame_ports_999999999_1").write_text("../../escaped fastrtps_port7010 fastrtps_port7010_el\n")
    assert dds_shared_memory.keep_off_quarantined_ports(tmp_path) == ["fastrtps_port7010"]
    assert sorted(path.name for path in tmp_path.iterdir()) == ["fastrtps_port7010_el",
                                                                 "flame_ports_999999999_1.dead"]


def test_after_a_mass_kill_a_starting_node_keeps_off_no_more_ports_than_fast_dds_can_step_over(tmp_path):
    """Fast DDS tries 100 ports before it gives up starting a participant: keeping off more would stop the node."""
    for k in range(40):  # 40 dead robots of two ports each
        (tmp_path / f"flame_ports_{999999000 + k}_1").write_text(f"fastrtps_port{20000 + k} fastrtps_port{7100 + k}\n")
    held = dds_shared_memory.keep_off_quarantined_ports(tmp_path)
    assert len(held) == dds_shared_memory.MAX_QUARANTINED_PORTS < 100
    assert len(list(tmp_path.glob("flame_ports_*.dead"))) == 40, "every death is dated, held or not"


def test_a_node_that_ends_normally_leaves_no_ports_to_keep_off(tmp_path):
    lock = os.open(tmp_path / "fastrtps_port7006_el", os.O_RDONLY | os.O_CREAT)
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        assert dds_shared_memory.record_own_ports(tmp_path) == ["fastrtps_port7006"]
        assert len(list(tmp_path.glob("flame_ports_*"))) == 1
        dds_shared_memory.forget_own_ports()
        assert not list(tmp_path.glob("flame_ports_*"))
    finally:
        os.close(lock)


def test_a_port_record_left_half_written_by_a_killed_node_is_removed_and_one_being_written_is_not(tmp_path):
    own_start = dds_shared_memory._start_time(os.getpid())
    leftover = tmp_path / f".flame_ports_{os.getpid()}_{own_start + 1}.partial"  # a dead process of our pid
    being_written = tmp_path / f".flame_ports_{os.getpid()}_{own_start}.partial"
    for partial in (leftover, being_written):
        partial.write_text("fastrtps_port7010 fastrtps_port70")
    assert dds_shared_memory.keep_off_quarantined_ports(tmp_path) == []
    assert not leftover.exists()
    assert being_written.exists()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_fleet_host_killed_and_restarted_again_and_again_registers_every_time_and_leaves_no_memory(fleet, tmp_path):
    """Issue: a fleet host restarted every ~8 s stopped registering for good. Every robot here trains
    toward the same target, so whichever robots a round hears, the global model's path is fixed."""
    rounds, kills = 16, 15
    run = tmp_path / "run"
    aggregator = fleet.toy_aggregator(run, num_rounds=rounds, min_clients=2, round_timeout=30.0,
                                      heartbeat_timeout=3.0, max_short_rounds=rounds)
    fleet.client("robot_0", partition=0, node_config="train-delay=0.5")
    dead: list[set[str]] = []
    for k in range(kills + 1):
        # Files of the dead older than FLAME_DDS_STALE_AGE_S (5 s by default) go at each start.
        host = fleet.fleet_host(f"host_{k}", robots={f"hosted_{i}": 0 for i in range(30)},
                                node_config="train-delay=0.5")
        deadline = time.monotonic() + 60
        while "'hosted_29' registered with" not in host.log:  # every restart is heard, each time
            if aggregator.popen.poll() is not None:
                break
            assert time.monotonic() < deadline, (
                f"host_{k} never registered all its robots; replaced port segments still mapped by the aggregator: "
                f"{_replaced_ports_mapped_by(aggregator.popen.pid)}, by the host (if it listens on one, nobody writes "
                f"there) {_replaced_ports_mapped_by(host.popen.pid)}\n{host.log[-3000:]}")
            time.sleep(0.1)
        if k == kills or aggregator.popen.poll() is not None:
            break
        time.sleep(3.0 + (k % 3))
        dead.append(_dds_files_of(host.popen.pid)[1])
        host.kill()
        host.popen.wait()
    assert aggregator.wait(timeout=300) == 0, aggregator.log[-3000:]
    start, end = load_model(run, 0), load_model(run, rounds)
    for name in start:  # every round aggregated someone, and everyone steps toward 1
        expected = 1.0 + (start[name].numpy() - 1.0) * (1.0 - toy.LEARNING_RATE) ** rounds
        np.testing.assert_allclose(end[name].numpy(), expected, rtol=1e-5, atol=1e-6)
    # What each killed host left in /dev/shm went with a later start (the last one's may be too young).
    left = {name for files in dead[:-1] for name in files if "port" not in name
            and (dds_shared_memory.SHM / name).exists()}
    assert not left, f"{len(left)} files of dead hosts still in /dev/shm: {sorted(left)[:6]}"
