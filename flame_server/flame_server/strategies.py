"""Flower strategies by name, built with the aggregator's parameters.

`fedopt` is Flower's `FedOpt` base class: in Flower it aggregates like FedAvg and only
stores the server-optimiser settings. That is what the FLAME paper's FedOpt row ran (its
figures sit next to FedAvg's); for an adaptive server optimiser pick fedadam, fedyogi or
fedadagrad.
"""

from __future__ import annotations

import inspect

from flwr.serverapp.strategy import Bulyan, FedTrimmedAvg, Strategy

from flame_transport.loading import load_object

STRATEGIES = {
    "fedavg": "flwr.serverapp.strategy:FedAvg",
    "fedavgm": "flwr.serverapp.strategy:FedAvgM",
    "fedadam": "flwr.serverapp.strategy:FedAdam",
    "fedopt": "flwr.serverapp.strategy.fedopt:FedOpt",
    "fedyogi": "flwr.serverapp.strategy:FedYogi",
    "fedadagrad": "flwr.serverapp.strategy:FedAdagrad",
    "fedprox": "flwr.serverapp.strategy:FedProx",
    "krum": "flwr.serverapp.strategy:Krum",
    "multikrum": "flwr.serverapp.strategy:MultiKrum",
    "bulyan": "flwr.serverapp.strategy:Bulyan",
    "fedmedian": "flwr.serverapp.strategy:FedMedian",
    "fedtrimmedavg": "flwr.serverapp.strategy:FedTrimmedAvg",
    "qfedavg": "flwr.serverapp.strategy:QFedAvg",
}


def strategy_class(name: str) -> type[Strategy]:
    spec = STRATEGIES.get(name.lower())
    if spec is None:
        if ":" not in name:
            raise ValueError(f"unknown strategy '{name}'; use one of {', '.join(STRATEGIES)} "
                             "or a 'module:Class' Flower strategy")
        spec = name
    cls = load_object(spec, "strategy")
    if not (inspect.isclass(cls) and issubclass(cls, Strategy)):
        raise ValueError(f"strategy '{name}' is not a flwr.serverapp.strategy.Strategy subclass")
    return cls


def build_strategy(name: str, *, min_clients: int, fraction_train: float, fraction_evaluate: float,
                   extra: dict) -> Strategy:
    """Instantiate a strategy; `extra` are its own keyword arguments (e.g. Krum's num_malicious_nodes)."""
    cls = strategy_class(name)
    accepted = inspect.signature(cls.__init__).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in accepted.values())
    unknown = [k for k in extra if k not in accepted and not takes_any]
    if unknown:
        options = [p for p in accepted if p != "self"]
        raise ValueError(f"strategy '{name}' takes no argument(s) {', '.join(unknown)}; "
                         f"it takes: {', '.join(options)}")
    common = {"min_available_nodes": min_clients, "min_train_nodes": min_clients,
              "min_evaluate_nodes": min_clients, "fraction_train": fraction_train,
              "fraction_evaluate": fraction_evaluate}
    kwargs = {k: v for k, v in common.items() if k in accepted}
    kwargs.update(extra)
    try:
        strategy = cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"strategy '{name}' rejected its arguments {kwargs}: {err}") from err
    problem = infeasibility(strategy)
    if problem:
        raise ValueError(f"strategy '{name}' cannot work as configured: {problem}")
    return strategy


def infeasibility(strategy: Strategy, sampled: int | None = None) -> str:
    """Why a robust strategy cannot aggregate `sampled` replies ("" if it can); by default, as few as a
    round may sample (`min_train_nodes`). Settings that need more would skip every aggregation
    (Bulyan) or silently not be robust at all (a trimmed mean that trims nothing)."""
    only = "rounds may sample only" if sampled is None else "this round had only"
    sampled = getattr(strategy, "min_train_nodes", None) if sampled is None else sampled
    if sampled is None:
        return ""
    raise_it = " (raise min_clients, or min_train_nodes in strategy_args)"
    if isinstance(strategy, Bulyan):
        need = 4 * strategy.num_malicious_nodes + 3
        if sampled < need:
            return (f"Bulyan with num_malicious_nodes={strategy.num_malicious_nodes} needs at least {need} "
                    f"(4f + 3) replies per round, but {only} {sampled}{raise_it}")
    elif isinstance(strategy, FedTrimmedAvg) and int(strategy.beta * sampled) == 0:
        return (f"FedTrimmedAvg with beta={strategy.beta} trims int(beta x {sampled}) = 0 replies from each tail "
                f"of {sampled}: it would be a plain mean; raise beta to at least {1 / sampled:.3g} or sample more")
    return ""
