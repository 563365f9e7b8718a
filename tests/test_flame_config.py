"""The FLAME ServerApp's run config: typed values, defaults, and errors that name the parameter."""

import pytest

from flame_server.flame_config import FlameConfig
from flame_transport.node_runner import StartupError


def test_defaults_and_typed_values():
    assert FlameConfig.from_run_config({}) == FlameConfig()
    config = FlameConfig.from_run_config({
        "strategy": "krum", "num_rounds": 4, "round_timeout": 60, "fraction_train": 1,
        "strategy_args": '{"num_malicious_nodes": 1}', "model_args": '{"image_size": 64}', "run_dir": "/tmp/r",
        "evaluation": '{"task": "close_box", "validation_envs": [400], "test_envs": [410], "mode": "ros"}'})
    # A params file writes 60 for 60.0: an integer is a valid float.
    assert config.round_timeout == 60.0 and isinstance(config.round_timeout, float) and config.fraction_train == 1.0
    assert config.strategy_args == {"num_malicious_nodes": 1} and config.model_args == {"image_size": 64}
    assert config.evaluation.test_envs == (410,) and config.evaluation.mode == "ros"
    assert FlameConfig.from_run_config({"evaluation": ""}).evaluation is None
    # A YAML mapping in a params file arrives as one parameter per key: taken as the JSON object.
    mapped = FlameConfig.from_run_config({"strategy_args.server_momentum": 0.9, "train_config.local-epochs": 2,
                                          "evaluation.task": "close_box", "evaluation.validation_envs": [400],
                                          "evaluation.test_envs": [410]})
    assert mapped.strategy_args == {"server_momentum": 0.9} and mapped.train_config == {"local-epochs": 2}
    assert mapped.evaluation.validation_envs == (400,)


@pytest.mark.parametrize("run_config, message", [
    ({"num_rounds": "many"}, "parameter 'num_rounds' must be int, got 'many'"),
    ({"num_rounds": True}, "parameter 'num_rounds' must be int, got True"),
    ({"round_timeout": "60"}, "parameter 'round_timeout' must be float, got '60'"),
    ({"strategy": 3}, "parameter 'strategy' must be str, got 3"),
    ({"num_rounds": 0}, "num_rounds must be at least 1, got 0"),
    ({"fraction_evaluate": -0.5}, "fraction_evaluate must lie in [0, 1], got -0.5"),
    ({"train_config": "[1]"}, "parameter 'train_config' must be a JSON object, got list"),
    ({"train_config": 5}, "parameter 'train_config' must be a JSON object in a string, got 5"),
    ({"evaluation": '{"task": "fly"}'}, "evaluation: missing key(s) validation_envs, test_envs"),
    ({"num_round": 3}, "unknown parameter(s) num_round (did you mean num_rounds?)"),
    ({"strategy_args": "{}", "strategy_args.beta": 0.2}, "'strategy_args' is given both as a value and as a mapping"),
    ({"secagg_max_weight": 0.0}, "secagg_max_weight must be a finite number above 0, got 0.0"),
])
def test_bad_values_are_named(run_config, message):
    with pytest.raises(StartupError) as refused:
        FlameConfig.from_run_config(run_config)
    assert message in str(refused.value)


@pytest.mark.parametrize("run_config, message", [
    ({"strategy": "krum"}, "strategy 'krum' needs more than the sum"),
    ({"dp_clipping_norm": 1.0}, "secure aggregation with differential privacy is not offered yet"),
    ({"strategy_args": '{"server_momentum": 0.9}'}, "takes min_train_nodes and min_evaluate_nodes of strategy_args, "
                                                     "not server_momentum"),
    ({"strategy_args": '{"min_train_nodes": 4}'}, ""),
])
def test_what_secure_aggregation_cannot_hide_behind_its_sum_is_refused_by_name(run_config, message):
    from flame_server import secure_aggregation

    config = FlameConfig.from_run_config({"secure_aggregation": True, **run_config})
    assert (message in secure_aggregation.refusal(config)) and bool(secure_aggregation.refusal(config)) == bool(message)
