"""Authenticated fleets, attacked by real processes that try to speak for others.

Each attack runs beside an honest authenticated fleet of three toy robots; the attack is refused
with its cause named, and the run ends with exactly the weights of the same fleet unattacked.
"""

import os
import re
import stat
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from fleet import Fleet, assert_forged_updates_dropped, train_replies

from flame_client.apps import toy
from flame_msgs.msg import Heartbeat
from flame_server.run_records import load_model
from flame_transport.trust import (
    AggregatorKeys,
    Challenges,
    Signer,
    TrustError,
    generate_keys,
    load_authorized_keys,
    load_private_key,
    sign_heartbeat,
    verify,
)

ROBOTS = ["robot_0", "robot_1", "robot_2"]
ROUNDS = 2


def authenticated_aggregator(fleet: Fleet, run_dir, **params):
    return fleet.toy_aggregator(run_dir, num_rounds=ROUNDS, min_clients=len(ROBOTS), **params)


def slow_robots(fleet: Fleet) -> None:
    """Robots that take a moment on every answer, so a rogue server's answer arrives first (the case
    the verifying client exists for); the rogue accepts only every other goal, evaluations among them.
    Training is long enough for discovery: the aggregator makes its action client for a robot for
    the first instruction, and the rogue's server must be matched by it before the later ones."""
    for i, robot in enumerate(ROBOTS):
        fleet.client(robot, partition=i, node_config="train-delay=4.0 evaluate-delay=1.0")


def final_weights(run_dir) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in load_model(run_dir, ROUNDS).items()}


def assert_same_weights(run_dir, expected) -> None:
    got = final_weights(run_dir)
    assert sorted(got) == sorted(expected)
    for name in expected:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)


def assert_every_reply_accepted(run_dir) -> None:
    for r in range(1, ROUNDS + 1):
        replies = train_replies(run_dir, r)
        assert sorted(replies) == ROBOTS and all(reply.accepted for reply in replies.values()), replies


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The honest authenticated run every attacked run must match."""
    tmp = tmp_path_factory.mktemp("clean")
    fleet = Fleet(tmp / "logs")
    try:
        fleet.authenticate(ROBOTS)
        aggregator = authenticated_aggregator(fleet, tmp / "run")
        for i, robot in enumerate(ROBOTS):
            fleet.client(robot, partition=i)
        assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
        assert "authenticated fleet: 3 robot(s) on the allow-list" in aggregator.log
        assert "open fleet" not in aggregator.log
        assert_every_reply_accepted(tmp / "run")
        return final_weights(tmp / "run")
    finally:
        fleet.close()


@pytest.fixture
def secure_fleet(fleet):
    fleet.authenticate(ROBOTS)
    return fleet


# -- keys ---------------------------------------------------------------------------------

def test_keys_are_generated_private_and_never_overwritten(tmp_path):
    result = subprocess.run([sys.executable, "-m", "flame_bringup.cli", "keys", "generate", "--out",
                             str(tmp_path / "k"), "--count", "2"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    for name in ("aggregator", "robot_0", "robot_1"):
        assert stat.S_IMODE((tmp_path / "k" / f"{name}.key").stat().st_mode) == 0o600
        assert (tmp_path / "k" / f"{name}.pub").is_file()
    assert sorted(load_authorized_keys(tmp_path / "k" / "authorized_keys.yaml")) == ["robot_0", "robot_1"]
    before = (tmp_path / "k" / "robot_0.key").read_bytes()
    again = subprocess.run([sys.executable, "-m", "flame_bringup.cli", "keys", "generate", "--out",
                            str(tmp_path / "k"), "--robots", "robot_0"], capture_output=True, text=True)
    assert again.returncode != 0 and "never overwritten" in again.stderr
    assert (tmp_path / "k" / "robot_0.key").read_bytes() == before


def test_bad_key_files_are_refused_with_what_is_wrong(tmp_path):
    generate_keys(tmp_path, ["robot_0", "robot_1"])
    os.chmod(tmp_path / "robot_0.key", 0o644)
    with pytest.raises(TrustError, match="accessible by others .*chmod 600"):
        load_private_key(tmp_path / "robot_0.key")
    with pytest.raises(TrustError, match="cannot read private key"):
        load_private_key(tmp_path / "missing.key")
    os.chmod(tmp_path / "aggregator.pub", 0o600)
    with pytest.raises(TrustError, match="not an unencrypted PEM private key"):
        load_private_key(tmp_path / "aggregator.pub")
    listed = (tmp_path / "authorized_keys.yaml").read_text().splitlines()
    key_0 = listed[1].split(": ")[1]
    (tmp_path / "shared.yaml").write_text(f"robot_0: {key_0}\nrobot_9: {key_0}\n")
    with pytest.raises(TrustError, match="'robot_0' and 'robot_9' share one public key"):
        load_authorized_keys(tmp_path / "shared.yaml")
    (tmp_path / "short.yaml").write_text("robot_0: abcd\n")
    with pytest.raises(TrustError, match="key of 'robot_0' is not 32 bytes of hex"):
        load_authorized_keys(tmp_path / "short.yaml")
    with pytest.raises(TrustError, match="needs both"):
        AggregatorKeys.load(str(tmp_path / "aggregator.key"), "")


def test_signatures_bind_their_kind_and_fields_and_challenges_are_good_once(tmp_path):
    generate_keys(tmp_path, ["robot_0"])
    signer = Signer(load_private_key(tmp_path / "robot_0.key"))
    beat = Heartbeat(client_id="robot_0", sequence=7, session="s")
    sign_heartbeat(signer, beat)
    assert verify(signer.public_key, beat.signature, "heartbeat", "robot_0", "s", 7)
    assert not verify(signer.public_key, beat.signature, "heartbeat", "robot_0", "s", 8)
    assert not verify(signer.public_key, beat.signature, "reply", "robot_0", "s", 7)
    # Field boundaries cannot be shifted: ("ab", "c") and ("a", "bc") sign differently.
    assert not verify(signer.public_key, signer.sign("x", "ab", "c"), "x", "a", "bc")
    challenges = Challenges(ttl_s=60)
    challenge = challenges.issue("robot_0")
    assert "not issued to 'robot_1'" in challenges.redeem("robot_1", challenge)
    assert challenges.redeem("robot_0", challenge) == ""
    assert "already used" in challenges.redeem("robot_0", challenge)
    assert "malformed" in challenges.redeem("robot_0", "junk")
    stale = Challenges(ttl_s=0.0)
    old = stale.issue("robot_0")
    time.sleep(1.1)
    assert "s old" in stale.redeem("robot_0", old)


@pytest.mark.slow
def test_an_open_fleet_says_so_and_half_a_key_set_stops_a_node(fleet, tmp_path):
    generate_keys(tmp_path / "k", ["robot_0"])
    half = fleet.toy_aggregator(tmp_path / "run_half", name="half", private_key=str(tmp_path / "k" / "aggregator.key"))
    assert half.wait(timeout=30) == 2
    assert "needs both private_key" in half.log
    os.chmod(tmp_path / "k" / "robot_0.key", 0o640)
    exposed = fleet.client("robot_0", private_key=str(tmp_path / "k" / "robot_0.key"),
                           aggregator_key=str(tmp_path / "k" / "aggregator.pub"))
    assert exposed.wait(timeout=30) == 2
    assert "is accessible by others (mode 640)" in exposed.log
    open_fleet = fleet.toy_aggregator(tmp_path / "run_open", name="open", num_rounds=1, min_clients=1)
    open_fleet.wait_for_log("open fleet: any node on this ROS domain can join", timeout=30)


# -- attacks on identity --------------------------------------------------------------------

@pytest.mark.slow
def test_an_impostor_without_the_key_is_refused_and_the_robot_keeps_its_place(secure_fleet, tmp_path, clean):
    fleet = secure_fleet
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    fleet.client("robot_0", partition=0)
    fleet.client("robot_1", partition=1)
    aggregator.wait_for_log("registered 'robot_1'", timeout=60)
    # One claims robot_1 with a key of its own (the aggregator's public key it has: it is public),
    # one claims robot_1 with no key at all, one claims robot_2 (not yet joined) likewise.
    generate_keys(tmp_path / "impostor", ["robot_1"])
    keyed = fleet.client("robot_1", partition=1, name="impostor_keyed", namespace="/impostor",
                         private_key=str(tmp_path / "impostor" / "robot_1.key"))
    keyless = fleet.client("robot_1", partition=1, name="impostor_keyless", namespace="/impostor2",
                           private_key="", aggregator_key="")
    aggregator.wait_for_log("refused a registration: registration as 'robot_1' carries a signature that does not "
                            "verify by that robot's key", timeout=60)
    keyless.wait_for_log("admits only authenticated robots", timeout=60)
    assert "registered 'robot_1'" not in keyed.log
    fleet.client("robot_2", partition=2)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert aggregator.log.count("registered 'robot_1'") == 1, "the impostor took robot_1's place"
    assert_every_reply_accepted(tmp_path / "run")
    assert_same_weights(tmp_path / "run", clean)


@pytest.mark.slow
def test_sybils_without_keys_do_not_make_up_the_fleet(secure_fleet, tmp_path, clean):
    fleet = secure_fleet
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    fleet.client("robot_0", partition=0)
    fleet.client("robot_1", partition=1)
    sybils = fleet.rogue("sybils", "20")
    assert sybils.wait(timeout=120) == 0, sybils.log
    answers = [line for line in sybils.log.splitlines() if line.startswith("sybil_")]
    assert len(answers) == 40
    assert all("accepted=False" in a and "is not on the allow-list" in a for a in answers), answers[:3]
    assert "configure_train" not in aggregator.log, "Sybils made up the minimum fleet"
    fleet.client("robot_2", partition=2)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert_every_reply_accepted(tmp_path / "run")
    assert_same_weights(tmp_path / "run", clean)


@pytest.mark.slow
def test_a_rogue_action_server_for_a_robot_gets_no_update_in(secure_fleet, tmp_path, clean):
    fleet = secure_fleet
    rogue = fleet.rogue("action_server", "robot_1")
    rogue.wait_for_log("serving /robot_1/instruction", timeout=60)
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    slow_robots(fleet)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert "answered instruction" in rogue.log and "refused" in rogue.log, "the rogue server was never asked"
    assert "dropped a result answer on /robot_1/instruction" in aggregator.log
    assert "dropped a goal answer on /robot_1/instruction: a refusal cannot be authenticated" in aggregator.log
    assert_every_reply_accepted(tmp_path / "run")
    assert_same_weights(tmp_path / "run", clean)


@pytest.mark.slow
def test_forged_updates_on_a_robots_topic_are_dropped_and_its_own_is_taken(secure_fleet, tmp_path, clean):
    fleet = secure_fleet
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    slow_robots(fleet)
    rogue = fleet.rogue("updates", "robot_1")
    rogue.wait_for_log("reading /robot_1/", timeout=60)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert_forged_updates_dropped(rogue, aggregator)
    assert_every_reply_accepted(tmp_path / "run")
    assert_same_weights(tmp_path / "run", clean)


@pytest.mark.slow
def test_a_replayed_reply_signed_by_the_robot_is_dropped(secure_fleet, tmp_path, clean):
    # The attacker holds a reply robot_1 really signed, and offers it for another instruction and run.
    fleet = secure_fleet
    rogue = fleet.rogue("action_server", "robot_1", str(fleet.keys / "robot_1.key"))
    rogue.wait_for_log("serving /robot_1/instruction", timeout=60)
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    slow_robots(fleet)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert "answered instruction" in rogue.log
    assert re.search(r"dropped a result answer on /robot_1/instruction: the reply belongs to run \d+, not to the "
                     r"current run", aggregator.log)
    assert_every_reply_accepted(tmp_path / "run")
    assert_same_weights(tmp_path / "run", clean)


@pytest.mark.slow
def test_forged_and_replayed_heartbeats_do_not_keep_a_dead_robot_alive(secure_fleet, tmp_path):
    fleet = secure_fleet
    rounds = 4
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=rounds, min_clients=2, round_timeout=60.0,
                                      heartbeat_timeout=3.0)
    fleet.client("robot_0", partition=0, node_config="train-delay=1.0")
    fleet.client("robot_1", partition=1, node_config="train-delay=1.0")
    victim = fleet.client("robot_2", partition=2, node_config="train-delay=2.0")
    forger = fleet.rogue("heartbeats", "robot_2")
    aggregator.wait_for_log("configure_train: Sampled 3 nodes", timeout=60)
    forger.wait_for_log("replayed 1 heartbeats of robot_2", timeout=30)
    time.sleep(0.5)
    victim.kill()
    started = time.monotonic()
    assert aggregator.wait(timeout=90) == 0, aggregator.log[-3000:]
    assert time.monotonic() - started < 45, "rounds waited the full timeout for the dead robot"
    assert "'robot_2' went silent" in aggregator.log
    assert re.search(r"dropped a heartbeat: heartbeat (\d+ )?of 'robot_2'", aggregator.log)
    ledgers = [train_replies(tmp_path / "run", r) for r in range(1, rounds + 1)]
    assert any("went silent" in replies.get("robot_2").reason for replies in ledgers if "robot_2" in replies
               and not replies["robot_2"].accepted)


def test_forged_and_replayed_instructions_to_a_robot_are_refused(secure_fleet, tmp_path):
    fleet = secure_fleet
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=ROUNDS, min_clients=2)
    robot = fleet.client("robot_1", partition=1)
    robot.wait_for_log("registered with /aggregator", timeout=60)
    run_id = re.search(r"\(run (\d+)\)", robot.log).group(1)
    forger = fleet.rogue("goals", "robot_1", run_id, str(fleet.keys / "aggregator.key"))
    assert forger.wait(timeout=120) == 0, forger.log
    outcomes = dict(line.split(": accepted=") for line in forger.log.splitlines() if ": accepted=" in line)
    assert outcomes == {"unsigned": "False", "wrong key": "False", "for another robot": "False",
                        "another run": "False", "captured": "True", "replayed": "False"}, forger.log
    for cause in ("is unsigned by the aggregator's key", "carries a signature that does not verify",
                  f"this robot is registered in run {run_id}", "was served before (a replay)"):
        assert cause in robot.log, cause
    fleet.client("robot_0", partition=0)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    for r in range(1, ROUNDS + 1):
        assert all(reply.accepted for reply in train_replies(tmp_path / "run", r).values())


@pytest.mark.slow
def test_forged_verdicts_are_not_believed(secure_fleet, tmp_path, clean):
    fleet = secure_fleet
    echo = fleet.rogue("verdicts")
    echo.wait_for_log("listening on", timeout=60)  # verdicts are volatile: one it was not there for is gone
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    echo.wait_for_log("matched the aggregator's verdict publisher", timeout=60)
    # Training takes a moment, so the robots' verdict listeners have matched the forger's publisher too.
    robots = [fleet.client(robot, partition=i, node_config="train-delay=2.0") for i, robot in enumerate(ROBOTS)]
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    echo.wait_for_log("verdict(s) flipped", timeout=30)
    time.sleep(1.0)
    for robot in robots:
        assert "update accepted by the aggregator" in robot.log
        assert "forged" not in robot.log, robot.log[-2000:]
    assert any("ignored a verdict: verdict on reply" in robot.log for robot in robots)
    assert_same_weights(tmp_path / "run", clean)


@pytest.mark.slow
def test_a_rogue_aggregator_gets_nothing_from_the_robots(secure_fleet, tmp_path, clean):
    # It lists the robots' public keys (they are public) but signs with a key of its own.
    fleet = secure_fleet
    generate_keys(tmp_path / "rogue_keys", [])
    (tmp_path / "rogue_keys" / "stolen.yaml").write_text((fleet.keys / "authorized_keys.yaml").read_text())
    rogue = fleet.toy_aggregator(tmp_path / "rogue_run", name="rogue_aggregator", num_rounds=ROUNDS, min_clients=1,
                                 private_key=str(tmp_path / "rogue_keys" / "aggregator.key"),
                                 authorized_keys=str(tmp_path / "rogue_keys" / "stolen.yaml"))
    rogue.wait_for_log("authenticated fleet", timeout=60)
    aggregator = authenticated_aggregator(fleet, tmp_path / "run")
    robots = [fleet.client(robot, partition=i) for i, robot in enumerate(ROBOTS)]
    assert aggregator.wait(timeout=180) == 0, aggregator.log[-3000:]
    assert_every_reply_accepted(tmp_path / "run")
    assert_same_weights(tmp_path / "run", clean)
    assert any("registration answer carries a signature that does not verify" in r.log for r in robots)
    rounds_of_the_rogue = sorted((tmp_path / "rogue_run").glob("round_00[1-9].json"))
    for path in rounds_of_the_rogue:
        assert not any(reply.accepted for reply in train_replies(tmp_path / "rogue_run", int(path.stem[-3:])).values())


@pytest.mark.parametrize("stated", [False, True], ids=["counts_unstated", "counts_in_the_allow_list"])
def test_an_insider_claiming_a_huge_dataset_cannot_take_over_fedavg(fleet, tmp_path, stated):
    """A keyed robot is who it says it is, not honest about its data: claiming 1e6 examples beside
    three robots claiming 10, its update would outweigh theirs 33,000 to 1."""
    robots = [*ROBOTS, "insider"]
    keys = fleet.authenticate(robots)
    if stated:  # the operator vouches for every robot's count
        allow_list = keys / "authorized_keys.yaml"
        entries = yaml.safe_load(allow_list.read_text())
        allow_list.write_text(yaml.safe_dump({rid: {"key": key, "num_examples": 10} for rid, key in entries.items()}))
    aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=1, min_clients=len(robots))
    for robot in ROBOTS:
        fleet.client(robot, partition=0)  # target 1, 10 examples
    fleet.client("insider", client_app="faulty_apps:inflated_weight_app", partition=4)  # target 5
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]

    reply = train_replies(tmp_path / "run", 1)["insider"]
    assert not reply.accepted
    assert ("the operator's count in the allow-list" if stated else "max_weight_ratio") in reply.reason, reply.reason
    start, end = load_model(tmp_path / "run", 0), load_model(tmp_path / "run", 1)
    for name in start:  # exactly the honest robots' step toward their target
        honest = start[name].numpy() + toy.LEARNING_RATE * (1.0 - start[name].numpy())
        np.testing.assert_allclose(end[name].numpy(), honest, rtol=1e-6, atol=1e-6)
