"""Real federations: an aggregator and robot clients as separate processes over DDS."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import secagg_app
import torch
from fleet import TESTS_DIR, Fleet, assert_forged_updates_dropped, train_replies
from quickstart_app import make_net

from flame_client.apps import toy
from flame_server import privacy
from flame_server.run_records import RoundRecord, RunSummary, load_model


def start_federation(fleet: Fleet, run_dir, *, rounds=2, min_clients=3, **params):
    return fleet.toy_aggregator(run_dir, num_rounds=rounds, min_clients=min_clients, **params)


def final_weights(run_dir, rounds) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in load_model(run_dir, rounds).items()}


def round_record(run_dir, server_round) -> RoundRecord:
    return RoundRecord.load(RoundRecord.path(run_dir, server_round))



def honest_run(tmp_path_factory, rounds=2):
    tmp = tmp_path_factory.mktemp("honest")
    fleet = Fleet(tmp / "logs")
    try:
        aggregator = start_federation(fleet, tmp / "run", rounds=rounds)
        clients = [fleet.client(f"robot_{i}", partition=i) for i in range(3)]
        assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
        return tmp / "run", aggregator, clients
    finally:
        fleet.close()


@pytest.fixture(scope="module")
def honest(tmp_path_factory):
    return honest_run(tmp_path_factory)


def test_a_federation_runs_its_rounds_and_writes_every_round(honest):
    run_dir, aggregator, clients = honest
    for r in range(3):
        assert (run_dir / f"round_{r:03d}.pt").is_file() and (run_dir / f"round_{r:03d}.json").is_file()
    assert not list(run_dir.glob(".*.tmp")), "a temporary file was left behind"
    for r in (1, 2):
        replies = train_replies(run_dir, r)
        assert sorted(replies) == ["robot_0", "robot_1", "robot_2"]
        assert all(reply.accepted for reply in replies.values())
        # Each update came on its robot's update topic, named by its reply, not inside it.
        assert all(reply.by_reference for reply in replies.values())
        # What each reply moved: its update's arrays (the model's size) and the reply itself (header, metrics).
        model_bytes = sum(t.numel() * t.element_size() for t in load_model(run_dir, r).values())
        assert all(model_bytes < reply.bytes_received < model_bytes + 64 * 1024 for reply in replies.values()), \
            {c: reply.bytes_received for c, reply in replies.items()}
        assert round_record(run_dir, r).train_metrics["train_loss"] > 0
    # The global weights went once per round on the latched model topic, not once per client.
    pushes = round_record(run_dir, 1).pushes
    assert [p.referenced_records for p in pushes] == [1, 1] and all(p.inline_records == 0 for p in pushes)
    summary = RunSummary.load(run_dir)
    assert summary.final_model == "round_002.pt" and set(summary.train_metrics) == {1, 2}
    for client in clients:
        assert "update accepted by the aggregator" in client.log


def test_the_global_model_is_the_weighted_average_of_the_updates(honest):
    """Toy training moves w halfway to a per-client target t_i = i + 1; FedAvg weights 10, 20, 30."""
    run_dir, _, _ = honest
    w = final_weights(run_dir, 0)
    targets, weights = np.array([1.0, 2.0, 3.0]), np.array([10, 20, 30]) / 60
    for _ in range(2):
        w = {k: sum(wi * (v + 0.5 * (t - v)) for t, wi in zip(targets, weights)) for k, v in w.items()}
    got = final_weights(run_dir, 2)
    for k in w:
        np.testing.assert_allclose(got[k], w[k], rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["fedavg", "fedadam"])
def test_ros_fleet_matches_flowers_own_engine(fleet, tmp_path, strategy):
    aggregator = start_federation(fleet, tmp_path / "run", rounds=3, strategy=strategy)
    for i in range(3):
        fleet.client(f"robot_{i}", partition=i)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    # Then the same federation under Flower's own engine (one after the other: 2 cores).
    reference, log = tmp_path / "flower.npz", tmp_path / "flower.log"
    with open(log, "wb") as out:
        done = subprocess.run([sys.executable, str(TESTS_DIR / "flower_reference.py"), "toy", "--strategy", strategy,
                               "--rounds", "3", "--clients", "3", "--out", str(reference)],
                              env=fleet.env, stdout=out, stderr=subprocess.STDOUT, timeout=240)
    assert done.returncode == 0, log.read_text()[-3000:]
    expected = dict(np.load(reference))
    got = final_weights(tmp_path / "run", 3)
    assert sorted(got) == sorted(expected)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], rtol=1e-5, atol=1e-7)
    assert not np.allclose(got["0.weight"], final_weights(tmp_path / "run", 0)["0.weight"])


@pytest.mark.slow
def test_a_client_killed_mid_round_leaves_the_round_to_the_others(fleet, tmp_path):
    # Every round takes a second of "training", so a client that joins late misses one round at most.
    rounds = 6
    aggregator = start_federation(fleet, tmp_path / "run", rounds=rounds, min_clients=2, round_timeout=30.0,
                                  heartbeat_timeout=3.0)
    fleet.client("robot_0", partition=0, node_config="train-delay=1.0")
    fleet.client("robot_1", partition=1, node_config="train-delay=1.0")
    victim = fleet.client("robot_2", partition=2, node_config="train-delay=2.0")
    # Kill robot_2 inside its 2-second training, in the first round that samples all three.
    aggregator.wait_for_log("configure_train: Sampled 3 nodes", timeout=60)
    time.sleep(0.5)
    victim.kill()
    started = time.monotonic()
    assert aggregator.wait(timeout=60) == 0, aggregator.log[-3000:]
    assert time.monotonic() - started < 30, "the round waited for the dead client until the timeout"
    ledgers = [train_replies(tmp_path / "run", r) for r in range(1, rounds + 1)]
    killed_in = next(r for r, replies in enumerate(ledgers, 1)
                     if "robot_2" in replies and not replies["robot_2"].accepted)
    assert killed_in < rounds, "robot_2 was killed in the last round; no round left to check"
    assert "went silent" in ledgers[killed_in - 1]["robot_2"].reason
    assert ledgers[killed_in - 1]["robot_0"].accepted and ledgers[killed_in - 1]["robot_1"].accepted
    for later in ledgers[killed_in:]:
        assert sorted(later) == ["robot_0", "robot_1"] and all(r.accepted for r in later.values())
    assert "'robot_2' went silent" in aggregator.log


BAD_CLIENTS = {
    # client id: (how it misbehaves, reason the aggregator must give)
    "robot_nan": (dict(client_app="faulty_apps:nan_app"), "holds 1 NaN/Inf value(s)"),
    "robot_inf": (dict(client_app="faulty_apps:inf_app"), "NaN/Inf value(s)"),
    "robot_shape": (dict(client_app="faulty_apps:wrong_shape_app"), "shape (11,), global model has (3, 4)"),
    "robot_dtype": (dict(client_app="faulty_apps:wrong_dtype_app"), "dtype float64, global model has float32"),
    "robot_corrupt": (dict(script=TESTS_DIR / "adversary_client.py", tamper="checksum"),
                      "checksum mismatch in array record 'arrays'"),
    "robot_stale": (dict(script=TESTS_DIR / "adversary_client.py", tamper="stale_round"),
                    "stale round: reply is for round"),
    "robot_spoof": (dict(script=TESTS_DIR / "adversary_client.py", tamper="sender"),
                    "reply from 'intruder', which is not a registered client"),
    "robot_longname": (dict(script=TESTS_DIR / "adversary_client.py", tamper="long_sender"),
                       "reply header 'sender' holds 100000 characters (at most 256)"),
    "robot_greedy": (dict(client_app="faulty_apps:huge_weight_app"),
                     "'num-examples' is 1000000000; it must be an integer in 1..1000"),
    "robot_negative": (dict(client_app="faulty_apps:negative_weight_app"),
                       "'num-examples' is -30; it must be an integer"),
    "robot_nanloss": (dict(client_app="faulty_apps:nan_loss_app"),
                      "metric 'train_loss' in record 'metrics' is NaN or infinite"),
    "robot_extrakey": (dict(client_app="faulty_apps:extra_metric_app"), "differ from the round's"),
}


@pytest.mark.slow
def test_bad_updates_are_rejected_logged_on_both_sides_and_never_aggregated(fleet, tmp_path, honest):
    honest_dir, _, _ = honest
    aggregator = start_federation(fleet, tmp_path / "run", rounds=2, min_clients=3 + len(BAD_CLIENTS),
                                  max_num_examples=1000)
    for i in range(3):
        fleet.client(f"robot_{i}", partition=i)
    bad = {cid: fleet.client(cid, partition=4 + k, **how) for k, (cid, (how, _)) in enumerate(BAD_CLIENTS.items())}
    assert aggregator.wait(timeout=180) == 0, aggregator.log[-3000:]
    for server_round in (1, 2):
        replies = train_replies(tmp_path / "run", server_round)
        assert {c for c, r in replies.items() if r.accepted} == {"robot_0", "robot_1", "robot_2"}
        for cid, (_, reason) in BAD_CLIENTS.items():
            assert reason in replies[cid].reason, (cid, replies[cid].reason)
    for cid, (_, reason) in BAD_CLIENTS.items():
        assert f"rejected update from '{cid}'" in aggregator.log and reason in aggregator.log
        bad[cid].wait_for_log("the aggregator rejected our update", timeout=10)
        assert reason in bad[cid].log
    assert "x" * 400 not in aggregator.log, "a liar's long string was written out at length"
    expected, got = final_weights(honest_dir, 2), final_weights(tmp_path / "run", 2)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], rtol=1e-6)


@pytest.mark.slow
def test_forged_updates_on_a_robots_topic_are_dropped_and_its_own_is_taken(fleet, tmp_path, honest):
    """Anyone on an open fleet's domain may publish on a robot's update topic."""
    honest_dir, _, _ = honest
    aggregator = start_federation(fleet, tmp_path / "run")
    for i in range(3):  # training takes long enough for the rogue to read the first round's updates
        fleet.client(f"robot_{i}", partition=i, node_config="train-delay=2.0")
    rogue = fleet.rogue("updates", "robot_1")
    rogue.wait_for_log("reading /robot_1/", timeout=60)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert_forged_updates_dropped(rogue, aggregator)
    for server_round in (1, 2):
        replies = train_replies(tmp_path / "run", server_round)
        assert all(r.accepted and r.by_reference for r in replies.values()), replies
    expected, got = final_weights(honest_dir, 2), final_weights(tmp_path / "run", 2)
    for name in expected:
        np.testing.assert_allclose(got[name], expected[name], rtol=1e-6, err_msg=name)


QUICKSTART_CONFIG = "num-server-rounds=3 fraction-train=1.0 local-epochs=2 batch-size=8 lr=0.05"


@pytest.mark.slow
def test_the_aggregator_hosts_a_quickstart_pytorch_app_like_flowers_own_engine(fleet, tmp_path):
    """Flower's quickstart-pytorch in structure (tests/quickstart_app.py), its ClientApp reading its run config
    as Flower's does: hosted by the aggregator and three robot clients, and run by Flower's Simulation Runtime
    with the same run config, the same final weights and central losses."""
    ros_out, flower_out = tmp_path / "ros.pt", tmp_path / "flower.pt"
    aggregator = fleet.aggregator(server_app="quickstart_app:server_app", run_dir=str(tmp_path / "run"),
                                  run_config=f"{QUICKSTART_CONFIG} out='{ros_out}'")
    for i in range(3):
        fleet.client(f"robot_{i}", client_app="quickstart_app:client_app", partition=i)
    assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    assert "hosting quickstart_app:server_app" in aggregator.log
    log = tmp_path / "flower.log"
    with open(log, "wb") as out:
        done = subprocess.run([sys.executable, str(TESTS_DIR / "flower_reference.py"), "apps", "--server-app",
                               "quickstart_app:server_app", "--client-app", "quickstart_app:client_app",
                               "--supernodes", "3", "--run-config", f"{QUICKSTART_CONFIG} out='{flower_out}'"],
                              env=fleet.env, stdout=out, stderr=subprocess.STDOUT, timeout=240)
    assert done.returncode == 0, log.read_text()[-3000:]
    ros, flower = torch.load(ros_out), torch.load(flower_out)
    assert sorted(ros) == sorted(flower)
    initial = make_net().state_dict()
    for name in flower:
        np.testing.assert_allclose(ros[name].numpy(), flower[name].numpy(), rtol=1e-5, atol=1e-7)
        assert not torch.equal(ros[name], initial[name]), f"{name} never trained"
    # The ServerApp's central evaluate_fn ran every round in both, to the same losses.
    ros_central, flower_central = (json.loads(Path(f"{p}.json").read_text())["central_loss"]
                                   for p in (ros_out, flower_out))
    assert sorted(ros_central) == ["0", "1", "2", "3"]
    for r in ros_central:
        assert ros_central[r] == pytest.approx(flower_central[r], rel=1e-5)
    assert ros_central["3"] < ros_central["0"]


@pytest.mark.slow
def test_a_server_app_whose_robots_never_train_fails_with_the_reason(fleet, tmp_path):
    """Issue: a ClientApp failing every train (here: its run config lacks the batch size) left the global model
    the initial one, and the aggregator logged "the ServerApp finished" and exited 0."""
    aggregator = fleet.aggregator(server_app="quickstart_app:server_app", run_dir=str(tmp_path / "run"),
                                  run_config=f"num-server-rounds=2 fraction-train=1.0 local-epochs=1 lr=0.05 "
                                             f"out='{tmp_path / 'ros.pt'}'")
    for i in range(3):
        fleet.client(f"robot_{i}", client_app="quickstart_app:client_app", partition=i)
    assert aggregator.wait(timeout=120) == 1, aggregator.log[-3000:]
    assert "none of the 6 train instruction(s) it sent got an accepted reply: no robot trained" in aggregator.log
    assert "KeyError: 'batch-size'" in fleet.processes[1].log


SECAGG_CONFIG = ("num-server-rounds=1 fraction-evaluate=0.5 local-epochs=1 learning-rate=0.1 batch-size=8 "
                 "num-shares=3 reconstruction-threshold=2 max-weight=9000 timeout=15.0 is-demo=false num-partitions=5")
# fl-dp-sa's config but for the noise: Gaussian noise draws differ between two runs, clipping does not.
# 25 sampled of 5 at fraction_fit 0.2 samples all five, so both engines aggregate the same robots.
DPSA_CONFIG = ("num-server-rounds=1 num-sampled-clients=25 noise-multiplier=0.0 clipping-norm=0.05 num-shares=3 "
               "reconstruction-threshold=2 batch-size=8 num-partitions=5")


def _over_ros_and_under_flower(fleet, tmp_path, app: str, config: str, robots: int = 5, robot_app: str = "",
                               **robot_params) -> tuple[dict, dict]:
    """The app over an authenticated fleet (its robots serving `robot_app`, by default the app's own ClientApp)
    and under Flower's Simulation Runtime: each one's final arrays."""
    ros_out, flower_out = tmp_path / "ros.npz", tmp_path / "flower.npz"
    names = [f"robot_{i}" for i in range(robots)]
    fleet.authenticate(names)
    aggregator = fleet.aggregator(server_app=f"{app}:server_app", run_dir=str(tmp_path / "run"),
                                  run_config=f"{config} out='{ros_out}'", start_with_robots=robots)
    for i, robot in enumerate(names):
        fleet.client(robot, client_app=robot_app or f"{app}:client_app", partition=i, **robot_params)
    assert aggregator.wait(timeout=240) == 0, aggregator.log[-3000:]
    assert f"aggregate_fit: received {robots} results and 0 failures" in aggregator.log, aggregator.log[-3000:]
    log = tmp_path / "flower.log"
    with open(log, "wb") as out:
        done = subprocess.run([sys.executable, str(TESTS_DIR / "flower_reference.py"), "apps", "--server-app",
                               f"{app}:server_app", "--client-app", f"{app}:client_app", "--supernodes", str(robots),
                               "--run-config", f"{config} out='{flower_out}'"],
                              env=fleet.env, stdout=out, stderr=subprocess.STDOUT, timeout=300)
    assert done.returncode == 0, log.read_text()[-3000:]
    ros, flower = np.load(ros_out), np.load(flower_out)
    assert sorted(ros.files) == sorted(flower.files)
    order = sorted(flower.files, key=lambda f: int(f.split("_")[1]))
    return [ros[name] for name in order], [flower[name] for name in order]


# SecAgg+ sums the updates exactly (its masks cancel), but each robot scales its weights by num-examples /
# max_weight and quantises them by stochastic rounding (unseeded, as in Flower) to steps of 2 x clipping range /
# quantisation range; the sum, over the summed scales, carries under one step per robot. One round of each
# engine is that close to the exact average, and so the two are within twice that.
SECAGG_STEP, SECAGG_SCALE = 2 * 8.0 / 2**22, 32 / 1000.0  # SecAggPlusWorkflow's defaults; 32 examples a robot
SECAGG_BOUND = 2 * SECAGG_STEP / SECAGG_SCALE


@pytest.mark.slow
def test_flowers_secure_aggregation_app_runs_over_ros_as_under_flowers_engine(fleet, tmp_path):
    """Flower's flower-secure-aggregation example in structure (tests/secagg_app.py: SecAggPlusWorkflow on the
    server, secaggplus_mod on the client): its four stages are train messages answered by config records
    (public keys, encrypted shares and masked vectors as list[bytes]). Over an authenticated ROS fleet of five
    robots and under Flower's Simulation Runtime, the same final weights."""
    ros, flower = _over_ros_and_under_flower(fleet, tmp_path, "secagg_app", SECAGG_CONFIG)
    initial = secagg_app.get_weights(secagg_app.make_net())
    for k, (got, expected) in enumerate(zip(ros, flower)):
        np.testing.assert_allclose(got, expected, rtol=0, atol=SECAGG_BOUND)
        assert not np.allclose(got, initial[k]), f"array {k} never trained"


@pytest.mark.slow
@pytest.mark.parametrize("mods", ["in the app", "by parameter"])
def test_flowers_dp_and_secure_aggregation_app_clips_over_ros_as_under_flowers_engine(fleet, tmp_path, mods):
    """Flower's fl-dp-sa example in structure (tests/dpsa_app.py: client-side fixed clipping, SecAgg+): over
    ROS and under Flower's engine the same final weights, and the global model moved no further than the
    clipping norm (every update clipped to it; FedAvg of such updates is no longer). At clipping norm 0.5 the
    same round moved it by 0.28. The mods work the same given to the robots (`client_mods`) around the
    app without them."""
    by_parameter = {"robot_app": "dpsa_app:bare_client_app",
                    "client_mods": "flwr.client.mod:secaggplus_mod,flwr.client.mod:fixedclipping_mod"}
    ros, flower = _over_ros_and_under_flower(fleet, tmp_path, "dpsa_app", DPSA_CONFIG,
                                             **(by_parameter if mods == "by parameter" else {}))
    initial = secagg_app.get_weights(secagg_app.make_net())
    for got, expected in zip(ros, flower):
        np.testing.assert_allclose(got, expected, rtol=0, atol=SECAGG_BOUND)
    moved = np.sqrt(sum(float(np.sum((got - start) ** 2)) for got, start in zip(ros, initial)))
    assert 0.01 < moved <= 0.05 + len(ros) * SECAGG_BOUND, f"the global model moved by {moved}, clipping norm 0.05"


@pytest.mark.slow
def test_differential_privacy_clips_every_update_to_its_norm_and_noise_moves_it(fleet, tmp_path):
    """The FLAME ServerApp with dp_clipping_norm: Flower's DifferentialPrivacyClientSideFixedClipping around
    FedAvg, and robots running fixedclipping_mod (client_mods). The toy robots step 0.5 of the way to 1, far
    more than the norm: each round moves the model by exactly the clipped step; with noise it lands elsewhere."""
    norm, rounds = 0.1, 2
    mods = {"client_mods": privacy.CLIENT_MOD}
    clipped = fleet.toy_aggregator(tmp_path / "clipped", num_rounds=rounds, dp_clipping_norm=norm)
    robots = [fleet.client(f"robot_{i}", partition=0, **mods) for i in range(2)]
    assert clipped.wait(timeout=120) == 0, clipped.log[-3000:]
    assert "differential privacy: updates clipped to 0.1 on the robots, noise multiplier 0" in clipped.log
    assert "replied with an error" not in clipped.log, "the clipping mod met an evaluate message"
    model = load_model(tmp_path / "clipped", 0)
    for _ in range(rounds):
        step = {name: toy.LEARNING_RATE * (1.0 - w.numpy()) for name, w in model.items()}
        scale = min(1.0, norm / np.sqrt(sum(float(np.sum(s ** 2)) for s in step.values())))
        model = {name: torch.from_numpy(w.numpy() + scale * step[name]) for name, w in model.items()}
    got = load_model(tmp_path / "clipped", rounds)
    for name in model:
        np.testing.assert_allclose(got[name].numpy(), model[name].numpy(), rtol=1e-5, atol=1e-6)
    for robot in robots:
        robot.stop()
    noisy = fleet.toy_aggregator(tmp_path / "noisy", num_rounds=1, dp_clipping_norm=norm, dp_noise_multiplier=1.0)
    for i in range(2):
        fleet.client(f"robot_{i}", partition=0, **mods)
    assert noisy.wait(timeout=120) == 0, noisy.log[-3000:]
    moved = np.sqrt(sum(float(np.sum((load_model(tmp_path / "noisy", 1)[n].numpy() - w.numpy()) ** 2))
                        for n, w in load_model(tmp_path / "noisy", 0).items()))
    # The clipped step (0.1) plus noise of std 1.0 x 0.1 / 2 robots in each of the toy model's 23 weights.
    assert 0.1 < moved < 0.6, moved


def test_the_privacy_accountant_gives_the_gaussian_mechanisms_known_epsilon():
    # One release at sigma 1, delta 1e-5: min over alpha of alpha/2 + log(1e5)/(alpha - 1), at alpha = 5.798.
    assert privacy.epsilon(1.0, 1, 1e-5) == pytest.approx(5.298, abs=1e-3)
    assert privacy.epsilon(1.0, 4) > privacy.epsilon(1.0, 1) > privacy.epsilon(2.0, 1)  # more rounds, less noise
    assert privacy.epsilon(0.0, 3) == float("inf") and privacy.epsilon(1.0, 0) == 0.0
    with pytest.raises(ValueError, match="0 < delta < 1"):
        privacy.epsilon(1.0, 1, delta=0.0)
