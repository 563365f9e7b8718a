"""Knobs: each setting declared once, and what is made from the declarations (flags, checks, the flat
preset, what travels to the aggregator and the robots)."""

import json
import subprocess

import pytest
import torch

from flame_bringup.cli import build_parser
from flame_bringup.presets import PARTS, PRESETS, Preset, all_knobs, axis_knobs
from flame_learning.checkpoints import (
    MODEL_ARGS_KEY,
    POLICY_FACTORY,
    CheckpointError,
    load_policy,
    model_path,
    model_spec,
    model_spec_path,
)
from flame_learning.evaluation import EvaluationConfig, EvaluationProtocol
from flame_learning.knobs import knobs
from flame_learning.policy import PolicyConfig, make_policy
from flame_learning.training import TrainConfig
from flame_transport.provenance import describe_code, provenance


def _actions(parser, *argv):
    sub = next(a for a in parser._actions if a.dest == "command")
    return {a.dest: a for a in sub.choices[argv[0]]._actions}


def test_every_knob_has_one_name_and_a_flag_with_its_help_in_demo_and_experiment():
    names = [k.name for k in all_knobs()]
    assert len(names) == len(set(names)), "two parts declare a knob of the same name"
    parser = build_parser()
    demo, experiment = _actions(parser, "demo"), _actions(parser, "experiment")
    for k in all_knobs():
        if not k.cli:
            continue
        assert k.option in demo[k.name].option_strings and demo[k.name].help == k.help
        assert demo[k.name].nargs is None
        if k.name != "attack":  # experiment sweeps attacks with --attacks
            assert experiment[k.name].nargs == ("+" if k.axis else None), k.name
    assert {"clients", "demos", "epochs", "rounds", "image_size", "learning_rate"} <= set(axis_knobs())


def test_a_preset_is_its_flat_settings_and_overrides_reach_the_part_they_set():
    for preset in PRESETS.values():
        assert Preset.from_settings(preset.settings()) == preset
        assert set(preset.settings()) == {"name", "task", "strategy", "strategy_args", *(k.name for k in all_knobs())}
    changed = PRESETS["default"].with_overrides(demos_per_client=3, learning_rate=5e-4, image_pool="spatial_softmax",
                                                validation_rollouts=4, attack="noise", attackers=1)
    assert changed.fleet.demos_per_client == 3 and changed.train.learning_rate == 5e-4
    assert changed.policy.image_pool == "spatial_softmax" and changed.evaluation.validation_rollouts == 4
    assert changed.byzantine.spec.name == "noise" and changed.attacker_envs == [7]
    with pytest.raises(ValueError, match="unknown preset setting"):
        PRESETS["default"].with_overrides(learning_rte=1e-3)


def test_the_parts_check_their_own_knobs_in_their_words():
    for part in PARTS.values():
        assert list(knobs(part)), part
    with pytest.raises(ValueError, match="rollouts_per_env must be at least 1, got 0"):
        EvaluationProtocol(rollouts_per_env=0)
    with pytest.raises(ValueError, match="image_size must be a positive multiple of 8, got 'big'"):
        PolicyConfig(image_size="big")


def test_the_evaluation_protocol_makes_the_aggregators_evaluation_with_rollouts_per_validation_env():
    protocol = EvaluationProtocol(eval_demos=2, validation_envs=3, test_envs=2, rollouts_per_env=2,
                                  validation_rollouts=5)
    config = EvaluationConfig.from_json(json.loads(json.dumps(protocol.config("close_box", "bags"))))
    assert config.validation_envs == (400, 401, 402) and config.test_envs == (410, 411)
    assert config.episodes_per_env("validation") == 5 and config.episodes_per_env("test") == 2
    assert EvaluationConfig.from_json(EvaluationProtocol().config("close_box", "b")).episodes_per_env("validation") == 5
    with pytest.raises(ValueError, match="validation_episodes must be a positive integer or null"):
        EvaluationConfig.from_json({**protocol.config("close_box", "bags"), "validation_episodes": 0})


def test_the_train_config_travels_as_the_config_record_it_is_read_back_from():
    config = PRESETS["default"].with_overrides(augment="random_shift", state_dropout=0.25).train
    record = config.to_flower()
    assert record["local-epochs"] == 5 and record["learning-rate"] == 1e-3 and record["augment"] == "random_shift"
    assert TrainConfig.from_flower(record, seed=config.seed) == config


def test_the_policy_config_travels_with_the_model_and_lies_are_refused(tmp_path):
    policy = PolicyConfig(image_size=32, image_norm="group", gripper_input="none", image_pool="spatial_softmax")
    assert PolicyConfig.from_json(json.loads(json.dumps(policy.to_json()))) == policy
    for lie, reason in (({"image_size": 33}, "multiple of 8"), ({"image_size": "32"}, "must be of type int"),
                        ({"layers": 3}, "unknown key"), ([32], "a JSON object")):
        with pytest.raises(ValueError, match=reason):
            PolicyConfig.from_json(lie)
    # A checkpoint is read with the shape written beside it, not guessed from its arrays.
    path = model_path(tmp_path, 1)
    torch.save(make_policy(**policy.to_json()).state_dict(), path)
    model_spec_path(path).write_text(json.dumps(model_spec(POLICY_FACTORY, policy.to_json())))
    assert load_policy(path).config == policy
    model_spec_path(path).write_text(json.dumps(model_spec(POLICY_FACTORY, {"image_size": 64})))
    with pytest.raises(CheckpointError):
        load_policy(path)  # the spec says 64 px; the arrays are for 32
    assert MODEL_ARGS_KEY == "model-args"


def test_results_rewritten_in_docs_do_not_make_the_code_uncommitted(monkeypatch, tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "table.md").write_text("old\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    monkeypatch.setenv("FLAME_ROOT", str(tmp_path))
    (tmp_path / "docs" / "table.md").write_text("a grid's new cell\n")
    assert provenance()["dirty"] is False
    (tmp_path / "code.py").write_text("x = 2\n")
    assert provenance()["dirty"] is True


def test_a_run_names_the_code_that_made_it(monkeypatch):
    monkeypatch.setenv("FLAME_COMMAND", "./flame demo --preset smoke")
    code = provenance()
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert code["revision"] == head and isinstance(code["dirty"], bool)
    assert code["command"] == "./flame demo --preset smoke"
    line = describe_code({"revision": "0123456789abcdef", "dirty": True, "command": "./flame demo"})
    assert line == "0123456789ab + uncommitted changes; command `./flame demo`"
    assert describe_code({"revision": None, "command": "x"}).startswith("unknown revision")
