"""Byzantine robots: each attack's effect on a train reply (the ClientApp called in-process on bags
recorded over ROS 2), the attack settings a preset accepts, who attacks, and the experiment's table."""

import json

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict
from flwr.app.message_type import MessageType

from flame_bringup.benchmark import BYZANTINE_APP, HONEST_APP, _robot_app
from flame_bringup.presets import PRESETS
from flame_client.apps.bc import app as bc_app
from flame_client.apps.byzantine import app as byzantine_app
from flame_client.apps.byzantine import shuffled_actions
from flame_client.attacks import Attack
from flame_learning.dataset import load_client_data
from flame_learning.policy import make_policy
from flame_learning.training import TrainConfig, action_rmse, train
from flame_transport.flower_compat import SUPERLINK_NODE_ID, parse_config, set_task_identity

TASK = "slide_block_to_target"
ENV = 6
IMAGE = 32
ROUND = 3
TRAIN_CONFIG = {"server-round": ROUND, "local-epochs": 1, "learning-rate": 1e-3}


@pytest.fixture(scope="module")
def bag_dir(demo_bags):
    """Two demonstrations of one environment (one to train on, one held out), recorded over ROS 2."""
    return str(demo_bags.env_dir(TASK, ENV, demos=2))


@pytest.fixture(scope="module")
def global_model():
    torch.manual_seed(3)
    model = make_policy(IMAGE)
    with torch.no_grad():  # a global model other than the initial one
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return model


def _train_message(model) -> Message:
    set_task_identity(run_id=1, node_id=SUPERLINK_NODE_ID)
    content = RecordDict({"arrays": ArrayRecord(model.state_dict()), "config": ConfigRecord(TRAIN_CONFIG)})
    return Message(content=content, dst_node_id=1, message_type=MessageType.TRAIN)


def _context(bag_dir: str, **attack) -> Context:
    node_config = {"bag-dir": bag_dir, "image-size": IMAGE, "seed": 2, **attack}
    return Context(run_id=1, node_id=1, node_config=node_config, state=RecordDict(), run_config={})


def _arrays(reply: Message) -> dict[str, np.ndarray]:
    assert not reply.has_error(), reply.error
    return {name: array.numpy() for name, array in reply.content["arrays"].items()}


@pytest.fixture(scope="module")
def honest(bag_dir, global_model):
    """The global model's weights, and the honest robot's reply (the BC app) to the same instruction."""
    reply = bc_app(_train_message(global_model), _context(bag_dir))
    return {k: v.numpy() for k, v in global_model.state_dict().items()}, _arrays(reply), reply.content["metrics"]


def _attacked(bag_dir, global_model, **attack) -> Message:
    return byzantine_app(_train_message(global_model), _context(bag_dir, **attack))


def test_sign_flip_sends_the_honest_update_reversed_and_scaled(bag_dir, global_model, honest):
    global_weights, local, honest_metrics = honest
    reply = _attacked(bag_dir, global_model, attack="sign_flip", **{"attack-scale": 3.0})
    sent = _arrays(reply)
    assert sent.keys() == global_weights.keys()
    for name, g in global_weights.items():
        assert sent[name].dtype == g.dtype and sent[name].shape == g.shape
        np.testing.assert_allclose(sent[name], g - 3.0 * (local[name] - g), rtol=1e-5, atol=1e-6, err_msg=name)
    assert dict(reply.content["metrics"]) == dict(honest_metrics)  # it claims what an honest robot claims
    default = _arrays(_attacked(bag_dir, global_model, attack="sign_flip"))  # scale 4 by default
    name = "head.0.weight"
    np.testing.assert_allclose(default[name], global_weights[name] - 4.0 * (local[name] - global_weights[name]),
                               rtol=1e-5, atol=1e-6)


def test_noise_is_centred_on_the_global_model_and_scale_times_the_honest_updates_size(bag_dir, global_model, honest):
    global_weights, local, _ = honest
    sent = _arrays(_attacked(bag_dir, global_model, attack="noise", **{"attack-scale": 2.0}))
    checked = 0
    for name, g in global_weights.items():
        if g.size < 5000:  # too few entries for a close estimate of a standard deviation
            continue
        noise, update = sent[name].astype(np.float64) - g, local[name].astype(np.float64) - g
        assert np.std(noise) == pytest.approx(2.0 * np.std(update), rel=0.05), name
        assert abs(np.mean(noise)) < 0.05 * np.std(noise), name
        assert abs(np.corrcoef(noise.ravel(), update.ravel())[0, 1]) < 0.05, name  # noise, not the update
        checked += 1
    assert checked >= 3
    again = _arrays(_attacked(bag_dir, global_model, attack="noise", **{"attack-scale": 2.0}))
    assert all(np.array_equal(again[k], sent[k]) for k in sent)  # seeded by the robot's seed and the round


def test_a_free_rider_sends_the_global_model_back_untrained_claiming_its_samples(bag_dir, global_model, honest):
    global_weights, _, honest_metrics = honest
    reply = _attacked(bag_dir, global_model, attack="free_rider")
    sent = _arrays(reply)
    assert all(np.array_equal(sent[k], g) for k, g in global_weights.items())
    metrics = reply.content["metrics"]
    data = load_client_data(bag_dir, IMAGE, seed=2)
    assert metrics["num-examples"] == honest_metrics["num-examples"] == len(data.train)
    assert metrics.keys() == honest_metrics.keys()  # or the aggregator would reject it as odd
    assert metrics["train_loss"] == pytest.approx(action_rmse(global_model, data.train) ** 2, rel=1e-5)


def test_label_shuffle_trains_the_honest_way_on_actions_permuted_across_samples(bag_dir, global_model, honest):
    global_weights, local, _ = honest
    data = load_client_data(bag_dir, IMAGE, seed=2)
    seed = 2 * 100_003 + ROUND  # the BC app's training seed for this robot and round
    shuffled = shuffled_actions(data.train, seed)
    assert torch.equal(shuffled.images, data.train.images) and torch.equal(shuffled.states, data.train.states)
    assert not torch.equal(shuffled.actions, data.train.actions)
    assert sorted(map(tuple, shuffled.actions.tolist())) == sorted(map(tuple, data.train.actions.tolist()))

    sent = _arrays(_attacked(bag_dir, global_model, attack="label_shuffle"))
    expected = make_policy(IMAGE)
    expected.load_state_dict(global_model.state_dict())
    train(expected, shuffled, TrainConfig.from_flower(TRAIN_CONFIG, seed=seed))
    for name, weights in expected.state_dict().items():
        np.testing.assert_array_equal(sent[name], weights.numpy(), err_msg=name)
    assert any(not np.array_equal(sent[k], local[k]) for k in sent)  # not what the honest robot sends


def test_evaluation_stays_honest(bag_dir, global_model):
    set_task_identity(run_id=1, node_id=SUPERLINK_NODE_ID)
    message = lambda: Message(content=RecordDict({"arrays": ArrayRecord(global_model.state_dict())}),  # noqa: E731
                              dst_node_id=1, message_type=MessageType.EVALUATE)
    attacked = byzantine_app(message(), _context(bag_dir, attack="sign_flip"))
    assert dict(attacked.content["metrics"]) == dict(bc_app(message(), _context(bag_dir)).content["metrics"])


@pytest.mark.parametrize("attack, reason", [
    ({}, "node_config has no 'attack'"),
    ({"attack": "sybil"}, "unknown attack 'sybil'; the attacks are sign_flip, noise, free_rider, label_shuffle"),
    ({"attack": "sign_flip", "attack-scale": -1.0}, "the scale must be a finite number >= 0, got -1.0"),
    ({"attack": "noise", "attack-scale": "loud"}, "the scale must be a finite number >= 0, got 'loud'"),
    ({"attack": "free_rider", "attack-scale": 2.0}, "attack 'free_rider' takes no scale"),
])
def test_bad_attack_settings_are_named(bag_dir, global_model, attack, reason):
    """The robot client turns these into error replies with the reason (as for the BC app's errors)."""
    with pytest.raises(ValueError, match=reason):
        byzantine_app(_train_message(global_model), _context(bag_dir, **attack))


@pytest.mark.parametrize("overrides, reason", [
    ({"attack": "sign_flip"}, "bad value for attackers (0 without an attack, 1..clients with one)"),
    ({"attack": "sign_flip", "attackers": 9}, "bad value for attackers"),
    ({"attackers": 2}, "bad value for attackers"),
    ({"attack": "sybil", "attackers": 2}, "bad value for attack (one of none, sign_flip, noise, free_rider"),
    ({"attack": "noise", "attackers": 2, "attack_scale": -0.5}, "the scale must be a finite number >= 0"),
    ({"attack": "label_shuffle", "attackers": 2, "attack_scale": 1.0}, "'label_shuffle' takes no scale"),
    ({"attack_scale": 1.0}, "bad value for attack_scale (given without an attack)"),
])
def test_a_preset_refuses_bad_attack_settings_by_name(overrides, reason):
    with pytest.raises(ValueError, match=reason.replace("(", r"\(").replace(")", r"\)")):
        PRESETS["byzantine"].with_overrides(**overrides)


def test_the_last_k_robots_attack_and_get_the_byzantine_app_with_their_attack():
    preset = PRESETS["byzantine"].with_overrides(attack="noise", attackers=2, attack_scale=5.0)
    assert preset.fleet.clients == preset.fleet.clients_per_round == 8 and preset.attacker_envs == [6, 7]
    apps = {e: _robot_app(preset, e) for e in preset.train_envs}
    assert all(apps[e] == (HONEST_APP, "") for e in range(6))
    for e in (6, 7):
        client_app, node_config = apps[e]
        assert client_app == BYZANTINE_APP
        assert Attack.from_node_config(parse_config(node_config)) == Attack("noise", 5.0)
    clean = PRESETS["byzantine"]
    assert clean.attacker_envs == [] and {_robot_app(clean, e) for e in clean.train_envs} == {(HONEST_APP, "")}


def test_the_experiment_table_puts_each_attack_beside_the_clean_run(tmp_path):
    from flame_bringup.experiment import write_table
    from flame_bringup.report import byzantine_record

    base = PRESETS["byzantine"]
    results = []
    for strategy, rmse in (("fedavg", {"none": 10.0, "sign_flip": 25.0}), ("krum", {"none": 12.0, "sign_flip": 12.6})):
        for attack, value in rmse.items():
            preset = base.with_overrides(strategy=strategy, attack=attack, attackers=0 if attack == "none" else 2)
            results.append({"task": "close_box", "strategy": strategy, "knobs": {"attack": attack},
                            "run": f"{strategy}-{attack}", "clients": 8, "byzantine": byzantine_record(preset),
                            "rmse": (value, 1.0), "success": (0.5, 0.5), "best_round": 3, "episodes": 5, "envs": 5})
    table = write_table(tmp_path, results, "byzantine", {"attack": ["none", "sign_flip"]}).read_text()
    assert ("| method | attack | attackers | RMSE ×1e−2 (scaled) close_box | success ± envs close_box | "
            "RMSE vs clean close_box |") in table
    assert "| FedAvg | none | 0 | 10.00 ± 1.00 | 0.50 ± 0.50 | (clean) |" in table
    assert "| FedAvg | sign_flip ×4 | 2 of 8 | 25.00 ± 1.00 | 0.50 ± 0.50 | +150 % |" in table
    assert "| Krum | sign_flip ×4 | 2 of 8 | 12.60 ± 1.00 | 0.50 ± 0.50 | +5 % |" in table
    assert "(attacks.png)" in table and (tmp_path / "attacks.png").stat().st_size > 0
    assert json.loads(json.dumps(results[1]["byzantine"])) == {"attack": "sign_flip", "scale": 4.0, "attackers": 2,
                                                             "robots": ["robot_6", "robot_7"]}


@pytest.mark.parametrize("args, message", [
    (["demo", "--preset", "byzantine", "--attack", "sybil", "--attackers", "2"], "bad value for attack (one of none"),
    (["demo", "--preset", "byzantine", "--attack", "noise"], "bad value for attackers (0 without an attack"),
    (["experiment", "--preset", "byzantine", "--tasks", "close_box", "--attackers", "2"],
     "--attackers and --attack-scale need --attacks"),
    (["experiment", "--preset", "byzantine", "--tasks", "close_box", "--attacks", "none", "sybil", "--attackers", "2"],
     "close_box-fedavg-sybil: preset 'byzantine': bad value for attack (one of none"),
])
@pytest.mark.slow
def test_the_command_line_names_bad_attack_settings_before_any_robot_starts(tmp_path, args, message):
    from test_flame_demo import flame  # stops the fleet should a case start one after all

    done = flame(tmp_path, *args, "--out", str(tmp_path / "run"), timeout=120)
    assert done.returncode != 0 and message in done.stderr, done.stderr[-2000:]
    assert not (tmp_path / "run").exists()


def test_an_experiment_folder_accumulates_the_cells_run_in_it(tmp_path):
    """A grid run in parts (all methods clean and under sign_flip, then two under more attacks) gives one table."""
    from flame_bringup.experiment import _earlier_results, _merged, _same_axes

    def cell(run, knobs, rmse):
        (tmp_path / run).mkdir(exist_ok=True)
        return {"run": run, "knobs": knobs, "rmse": (rmse, 0.0)}

    earlier = [cell("fedavg-none", {"attack": "none"}, 10.0), cell("krum-none", {"attack": "none"}, 12.0),
               cell("fedavg-rounds2", {"rounds": 2}, 9.0), cell("krum-sign_flip", {"attack": "sign_flip"}, 13.0)]
    for run in ("fedavg-none", "krum-none", "fedavg-rounds2"):
        (tmp_path / run / "report.md").write_text("done")  # krum-sign_flip never finished
    (tmp_path / "results.json").write_text(json.dumps(earlier))
    kept = _earlier_results(tmp_path)
    assert [r["run"] for r in kept] == ["fedavg-none", "krum-none", "fedavg-rounds2"]  # the finished ones
    merged = _merged(kept, [cell("fedavg-none", {"attack": "none"}, 10.5),
                            cell("fedavg-noise", {"attack": "noise"}, 20)])
    # results.json keeps the cell of other axes; the table holds the cells with the same axes.
    assert [(r["run"], r["rmse"][0]) for r in merged] == [("fedavg-none", 10.5), ("krum-none", 12.0),
                                                          ("fedavg-rounds2", 9.0), ("fedavg-noise", 20)]
    assert [r["run"] for r in _same_axes(merged, {"attack": ["none", "noise"]})] == [
        "fedavg-none", "krum-none", "fedavg-noise"]
