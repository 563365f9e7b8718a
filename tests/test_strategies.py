"""Strategies by name: every Flower strategy the issue names builds, bad names fail clearly."""

import re

import pytest
from flwr.serverapp.strategy import FedAvg, Krum, Strategy
from flwr.serverapp.strategy.fedopt import FedOpt

from flame_server.strategies import STRATEGIES, build_strategy


def build(name, **extra):
    return build_strategy(name, min_clients=4, fraction_train=0.5, fraction_evaluate=0.25, extra=extra)


REQUIRED_ARGUMENTS = {"qfedavg": {"client_learning_rate": 0.1}, "fedtrimmedavg": {"beta": 0.25}}


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_every_named_strategy_is_a_stock_flower_strategy(name):
    strategy = build(name, **REQUIRED_ARGUMENTS.get(name, {}))
    assert isinstance(strategy, Strategy)
    assert type(strategy).__module__.startswith("flwr.serverapp.strategy")
    assert strategy.min_available_nodes == 4 and strategy.fraction_train == 0.5


def test_fedopt_is_flowers_fedopt_which_aggregates_like_fedavg():
    strategy = build("fedopt")
    assert type(strategy) is FedOpt
    assert type(strategy).aggregate_train is FedAvg.aggregate_train


def test_strategy_arguments_are_passed_and_checked():
    assert build("krum", num_malicious_nodes=1).num_malicious_nodes == 1
    with pytest.raises(ValueError, match="strategy 'krum' takes no argument\\(s\\) momentum; it takes: "
                                         ".*num_malicious_nodes"):
        build("krum", momentum=0.9)


def test_a_missing_required_argument_is_named():
    with pytest.raises(ValueError, match="strategy 'qfedavg' rejected its arguments .*client_learning_rate"):
        build("qfedavg")


def test_module_class_paths_are_accepted():
    assert type(build("flwr.serverapp.strategy:Krum")) is Krum


@pytest.mark.parametrize("name, reason", [
    ("fedsgdx", "unknown strategy 'fedsgdx'; use one of fedavg, fedavgm"),
    ("json:JSONDecoder", "not a flwr.serverapp.strategy.Strategy subclass"),
    ("no_such_module:X", "cannot import module 'no_such_module'"),
    ("flwr.serverapp.strategy:Nope", "has no attribute 'Nope'"),
])
def test_bad_strategy_names_fail_with_a_reason(name, reason):
    with pytest.raises(ValueError, match=reason):
        build(name)


@pytest.mark.parametrize("name, extra, reason", [
    ("bulyan", {"num_malicious_nodes": 1}, "needs at least 7 (4f + 3) replies per round, but rounds may sample only 4"),
    ("fedtrimmedavg", {}, "trims int(beta x 4) = 0 replies from each tail of 4: it would be a plain mean"),
])
def test_settings_that_can_never_work_are_refused_with_the_reason(name, extra, reason):
    with pytest.raises(ValueError, match=re.escape(reason)):
        build(name, **extra)
    assert build(name, **extra, min_train_nodes=8)  # enough robots sampled every round


def test_a_strategy_that_overrides_start_cannot_be_watched():
    from flame_transport.flower_compat import observe_aggregation

    class OwnLoop(FedAvg):
        def start(self, *args, **kwargs):
            return super().start(*args, **kwargs)

    with pytest.raises(TypeError, match="OwnLoop overrides Strategy.start"):
        observe_aggregation(OwnLoop())
    watched, log = observe_aggregation(FedAvg(fraction_train=0.5))
    assert type(watched).__name__ == "FedAvg" and watched.fraction_train == 0.5 and log.aggregate_s == {}


def test_the_global_model_keeps_the_dtypes_it_started_with_under_a_float64_server_optimiser():
    """FedAdam and the other server optimisers compute in float64; robots train float32 and their
    updates would be refused as of another dtype from round 2 on (found by the Table II grid)."""
    import numpy as np
    from flwr.app import Array, ArrayRecord
    from flwr.serverapp.strategy import FedAvg

    from flame_transport.flower_compat import observe_aggregation

    class Float64Server(FedAvg):
        def configure_train(self, server_round, arrays, config, grid):
            return []

        def aggregate_train(self, server_round, replies):
            return ArrayRecord({"w": Array(np.full(3, 0.5, np.float64)), "n": Array(np.ones(2, np.int64))}), None

    watched, _log = observe_aggregation(Float64Server())
    start = ArrayRecord({"w": Array(np.zeros(3, np.float32)), "n": Array(np.zeros(2, np.int64))})
    watched.configure_train(1, start, None, None)
    arrays, _ = watched.aggregate_train(1, [])
    assert arrays["w"].dtype == "float32" and arrays["n"].dtype == "int64"
    np.testing.assert_array_equal(arrays["w"].numpy(), np.full(3, 0.5, np.float32))
