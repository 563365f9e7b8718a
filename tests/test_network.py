"""Hosts on a network that fails, with real processes: the aggregator in a hub namespace, robots on two
hosts joined to it by veth links (tests/netns.py), DDS over UDP across those links.

Host b's link goes down in the middle of a round (its robots are training) and comes back later; no
process is restarted. The round ends without b's robots once their heartbeats stop, the run goes on with
host a's, and once the link is back b's robots are heard again and take part in later rounds. Cut for
less than Fast DDS's participant lease, the participants stay matched and traffic simply resumes; cut for
longer, each side drops the other's participant and must discover it again."""

import re
import sys
import time
from dataclasses import dataclass

import pytest
from fleet import TESTS_DIR, Fleet, Process, train_replies
from netns import Topology, fleet_on_network, shared_memory_segments

from flame_server.run_records import RoundRecord, RunSummary

HOSTS = {"a": {"robot_a0": 0, "robot_a1": 1}, "b": {"robot_b0": 2, "robot_b1": 3}}
TRAIN_DELAY_S = 2.0   # every robot "trains" this long, so a round is in progress when the link drops
LEASE_S = 20.0        # Fast DDS's default participant lease (rmw_fastrtps leaves it as it is)
ROUND_TIMEOUT_S = 25.0
HEARTBEAT_TIMEOUT_S = 3.0
RATE = "50mbit"       # host a's link


@dataclass(frozen=True)
class Cut:
    seconds: float    # how long host b's link is down
    rounds: int       # about 3 before the cut, 1 + (seconds - 3) / 2 during it, the rest with b back


WITHIN_LEASE, PAST_LEASE = Cut(seconds=8.0, rounds=10), Cut(seconds=LEASE_S + 6.0, rounds=20)


def start_robots(fleet: Fleet, net: Topology, host: str, robots: dict[str, int]) -> Process:
    """The robots of one host (client id -> data partition), in one fleet-host process."""
    return fleet.fleet_host(f"fleet_{host}", robots=robots, node_config=f"train-delay={TRAIN_DELAY_S}",
                            heartbeat_period=0.5, **net.on(host))


def logged_by(host: Process, robot: str, text: str) -> bool:
    """Whether the fleet host logged `text` for one of its robots (its lines name the robot)."""
    return any(f".{robot}]: " in line and text in line for line in host.log.splitlines())


@pytest.fixture
def network(tmp_path):
    yield from fleet_on_network(tmp_path / "logs", list(HOSTS))


def wait_until(condition, timeout: float, process: Process, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.popen.poll() is None, f"{process.name} exited while waiting for {what}:\n{process.log[-3000:]}"
        assert time.monotonic() < deadline, f"no {what} within {timeout:g} s:\n{process.log[-3000:]}"
        time.sleep(0.05)


def heard(probe: Process, what: str, robot: str) -> list[tuple[float, str]]:
    """(time, rest of the line) of the probe's lines of one kind ("first", "back", "feedback") about a robot."""
    lines = []
    for line in probe.log.splitlines():
        parts = line.split(maxsplit=3)
        if len(parts) >= 3 and parts[1] == what and parts[2] == robot:
            lines.append((float(parts[0]), parts[3] if len(parts) > 3 else ""))
    return lines


# The fast tier's network case is the short cut; the one past the lease is slow.
@pytest.mark.parametrize("cut", [WITHIN_LEASE, pytest.param(PAST_LEASE, marks=pytest.mark.slow)],
                         ids=["within_lease", "past_lease"])
def test_a_host_cut_off_mid_round_is_left_out_and_rejoins_by_itself_when_its_link_is_back(network, tmp_path, cut):
    fleet, net = network
    run = tmp_path / "run"
    a_ids, b_ids = sorted(HOSTS["a"]), sorted(HOSTS["b"])
    net.rate_limit("a", RATE)
    started = time.monotonic()
    aggregator = fleet.toy_aggregator(run, num_rounds=cut.rounds, min_clients=2, fraction_train=1.0,
                                      fraction_evaluate=0.0, round_timeout=ROUND_TIMEOUT_S,
                                      heartbeat_timeout=HEARTBEAT_TIMEOUT_S, **net.on("hub"))
    probe = fleet.start("probe", [sys.executable, str(TESTS_DIR / "probe.py"), *b_ids], **net.on("hub"))
    robots = {host: start_robots(fleet, net, host, ids) for host, ids in HOSTS.items()}

    # Cut in the second round that samples all four (b's instruction servers are known by then), once b's
    # robots have their instructions: the previous round's record is written before this round starts.
    wait_until(lambda: aggregator.log.count("configure_train: Sampled 4 nodes") >= 2, 120, aggregator,
               "second round with all four robots")
    cut_round = max(r for r in range(cut.rounds + 1) if r == 0 or RoundRecord.path(run, r).exists()) + 1
    previous_end = RoundRecord.path(run, cut_round - 1).stat().st_mtime if cut_round > 1 else 0.0
    wait_until(lambda: all(any(t > previous_end and stage == "received" for t, stage in heard(probe, "feedback", c))
                           for c in b_ids), 20, probe, f"b's robots serving round {cut_round}")
    time.sleep(TRAIN_DELAY_S / 4)
    b_bytes_up = net.hub_bytes("b")
    net.cut("b")
    cut_at = time.time()
    for process in fleet.processes:  # UDP only: shared memory would bypass the veths
        assert shared_memory_segments(process.popen.pid) == [], process.name
    time.sleep(max(0.0, cut_at + cut.seconds - time.time()))
    assert robots["b"].popen.poll() is None, f"host b died while cut off:\n{robots['b'].log[-3000:]}"
    restored_at = time.time()
    net.restore("b")
    up_at = time.time()  # the kernel has the veths up (carrier) again
    assert aggregator.wait(timeout=180) == 0, aggregator.log[-3000:]
    wall_s = time.monotonic() - started
    b_bytes_end = net.hub_bytes("b")

    ledgers = {r: train_replies(run, r) for r in range(1, cut.rounds + 1)}
    ended_at = {r: RoundRecord.path(run, r).stat().st_mtime for r in ledgers}

    # The round in progress when the link went down ends without b once b's heartbeats stop (not at the
    # round timeout), with a's updates. b's robots finished their instruction, into the void.
    in_cut = ledgers[cut_round]
    assert all(in_cut[c].accepted for c in a_ids), {c: in_cut[c] for c in a_ids}
    for c in b_ids:
        assert not in_cut[c].accepted and f"'{c}' went silent" in in_cut[c].reason, (c, in_cut[c])
    assert RoundRecord.load(RoundRecord.path(run, cut_round)).wall_s < ROUND_TIMEOUT_S
    for c in b_ids:
        assert logged_by(robots["b"], c, f"round {cut_round}: served 'train'"), robots["b"].log[-3000:]

    # While b is away, rounds go on with a's two robots only: b is not sampled.
    away = [r for r in ledgers if cut_round < r and ended_at[r] < restored_at]
    assert len(away) >= (cut.seconds - HEARTBEAT_TIMEOUT_S) // (2 * TRAIN_DELAY_S), f"rounds {away} without b"
    for r in away:
        assert sorted(ledgers[r]) == a_ids and all(ledgers[r][c].accepted for c in a_ids), (r, ledgers[r])

    # Back on the link, the same b processes are heard again and their updates taken, to the last round.
    back = [r for r in ledgers if r > cut_round and all(c in ledgers[r] and ledgers[r][c].accepted for c in b_ids)]
    assert back, f"b's robots never took part again after round {cut_round}:\n{aggregator.log[-3000:]}"
    assert ended_at[back[0]] > restored_at and back[-1] == cut.rounds, back
    for r in range(cut_round, cut.rounds + 1):  # (the first round may start before all four registered)
        assert all(c in ledgers[r] and ledgers[r][c].accepted for c in a_ids), (r, ledgers[r])
    assert RunSummary.load(run).num_rounds == cut.rounds
    assert robots["b"].popen.poll() is None
    for c in b_ids:
        assert logged_by(robots["b"], c, "update accepted by the aggregator"), c

    # A bystander in the hub heard nothing from b while the link was down, and b again soon after.
    rediscovery = {}
    for c in b_ids:
        returns = [(t, rest) for t, rest in heard(probe, "back", c) if t > cut_at]
        assert returns, f"the probe never heard {c} again:\n{probe.log[-2000:]}"
        t, rest = returns[0]
        assert float(rest.split()[1]) >= cut.seconds - 1, rest  # after a silence as long as the cut
        rediscovery[c] = t - up_at
    assert max(rediscovery.values()) < 10.0, rediscovery

    # The traffic crossed the veths: b's link carried it before and after the cut, and host a's went
    # through its token bucket.
    assert min(b_bytes_up) > 10_000 and min(b_bytes_end) > min(b_bytes_up) + 10_000, (b_bytes_up, b_bytes_end)
    qdisc = net.qdisc("a")
    sent = re.search(r"Sent (\d+) bytes", qdisc)
    assert "tbf" in qdisc and f"rate {RATE[:-4]}Mbit" in qdisc and sent and int(sent.group(1)) > 10_000, qdisc
    assert "a callback failed" not in aggregator.log
    late = aggregator.log.count("ignored a late reply")
    print(f"\n{cut.seconds:g} s cut in round {cut_round}: {len(away)} rounds without b, b back in round {back[0]}; "
          f"b heard {', '.join(f'{c} {s:.1f} s' for c, s in rediscovery.items())} after the link was up "
          f"({up_at - restored_at:.1f} s to bring it up); {late} late replies ignored; wall time {wall_s:.0f} s")
