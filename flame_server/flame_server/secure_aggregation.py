"""The FLAME ServerApp's rounds under secure aggregation (SecAgg+): the aggregator learns only the
weighted sum of the robots' updates, never one robot's.

Flower runs SecAgg+ as a workflow of its legacy server API (`SecAggPlusWorkflow` inside a
`DefaultWorkflow`, on a `LegacyContext` with a legacy strategy): each round is four train exchanges
(key setup, share keys, collect masked vectors, unmask) and only the unmasked sum reaches the strategy's
`aggregate_fit`. So these rounds run FedAvg, the only FLAME strategy that needs nothing but that sum
(FedAvg weighted by each robot's sample count, which the robot applies before masking, up to
`secagg_max_weight`). The robots host `flame_client.apps.bc_secagg`. Every round is recorded as the
message-API rounds are (`RunWriter.end_of_round`: checkpoint, round record, central evaluation), and
the best round is rolled out on test as usual: a round is recorded once its federated evaluation is
over, as in the message API (the legacy workflow evaluates centrally before that, so its centralized
evaluation is left unused). A run that stops cannot be resumed: the legacy workflow always begins at
round 1.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from flwr.app import Array, ArrayRecord, Context
from flwr.common import Metrics, ndarrays_to_parameters
from flwr.server import LegacyContext, ServerConfig
from flwr.server.strategy import FedAvg
from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow

from flame_transport.flower_compat import AggregationLog, legacy_round

from .flame_config import FlameConfig
from .run_writer import RunWriter

CLIENT_APP = "flame_client.apps.bc_secagg:app"  # what the robots of a secure-aggregation run host
STRATEGIES = ("fedavg",)
# Of the message-API strategy's arguments, those the legacy FedAvg of these rounds takes, under its names.
STRATEGY_ARGS = {"min_train_nodes": "min_fit_clients", "min_evaluate_nodes": "min_evaluate_clients"}


def refusal(config: FlameConfig) -> str:
    """Why this run cannot be securely aggregated ("" if it can)."""
    if config.strategy.lower() not in STRATEGIES:
        return (f"secure aggregation hides every robot's update and shows the aggregator only their sum, so it "
                f"runs FedAvg; strategy '{config.strategy}' needs more than the sum")
    if config.dp_clipping_norm:
        return "secure aggregation with differential privacy is not offered yet: choose one"
    unknown = sorted(set(config.strategy_args) - set(STRATEGY_ARGS))
    if unknown:
        return (f"secure aggregation's FedAvg takes {' and '.join(STRATEGY_ARGS)} of strategy_args, not "
                f"{', '.join(unknown)}")
    return ""


def _shares(value: float) -> int | float:
    """Flower's convention: a count, or a fraction (at most 1) of the round's robots or shares."""
    return value if value <= 1.0 else int(value)


class _RoundLog:
    """Which round the legacy strategy is in, and what it aggregated: the legacy API's hooks know less
    than the message API's (its metric aggregation is told no round)."""

    def __init__(self, aggregation: AggregationLog):
        self.aggregation = aggregation
        self.round = 0
        self.aggregated: set[int] = set()

    def weighted(self, into: dict):
        def aggregate(metrics: list[tuple[int, Metrics]]) -> Metrics:
            total = sum(n for n, _ in metrics)
            keys = set.intersection(*(set(m) for _, m in metrics)) if metrics else set()
            averaged = {k: sum(n * float(m[k]) for n, m in metrics) / total for k in sorted(keys)
                        if total and all(isinstance(m[k], (int, float)) for _, m in metrics)}
            into[self.round] = averaged
            return averaged
        return aggregate


class _SecureFedAvg(FedAvg):
    """Flower's legacy FedAvg, timing its aggregation of the one unmasked sum SecAgg+ hands it."""

    def __init__(self, log: _RoundLog, say, **kwargs):
        super().__init__(**kwargs)
        self._log, self._say = log, say

    def aggregate_fit(self, server_round, results, failures):
        # SecAgg+ keeps the robots' results for their counts and metrics, each carrying the unmasked aggregate.
        weights = {id(res.parameters) for _, res in results}
        self._say(f"round {server_round}: SecAgg+ hands FedAvg {len(results)} robots' results carrying "
                  f"{len(weights)} set(s) of weights, the unmasked aggregate; no robot's update of its own")
        started = time.perf_counter()
        aggregated = super().aggregate_fit(server_round, results, failures)
        self._log.aggregation.aggregate_s[server_round] = time.perf_counter() - started
        if aggregated[0] is not None:
            self._log.aggregated.add(server_round)
        return aggregated


def run_rounds(grid, context: Context, config: FlameConfig, model: torch.nn.Module, writer: RunWriter,
               aggregation: AggregationLog, train_config: dict, evaluate_config: dict, say) -> None:
    """All of the run's rounds, SecAgg+ around FedAvg; each round recorded by `writer`; `say` logs."""
    reference = {name: tensor.detach().cpu().numpy() for name, tensor in model.state_dict().items()}
    log = _RoundLog(aggregation)

    def configure(base: dict):
        def config_of(server_round: int) -> dict:
            log.round = server_round
            return {**base, "server-round": server_round}
        return config_of

    def record(server_round: int, parameters) -> None:
        if server_round and server_round not in log.aggregated:
            aggregation.unchanged.add(server_round)
        writer.end_of_round(server_round, ArrayRecord({
            name: Array(np.asarray(p).astype(ref.dtype, copy=False).reshape(ref.shape))
            for (name, ref), p in zip(reference.items(), parameters)}))

    flower_evaluation = DefaultWorkflow().evaluate_workflow

    def evaluate_then_record(grid, legacy: LegacyContext) -> None:
        flower_evaluation(grid, legacy)
        server_round, arrays = legacy_round(legacy)
        record(server_round, arrays.to_numpy_ndarrays())

    sampled = {legacy: int(config.strategy_args.get(ours, config.min_clients))
               for ours, legacy in STRATEGY_ARGS.items()}
    strategy = _SecureFedAvg(
        log, say, fraction_fit=config.fraction_train, fraction_evaluate=config.fraction_evaluate,
        min_available_clients=config.min_clients, **sampled,
        initial_parameters=ndarrays_to_parameters(list(reference.values())),
        on_fit_config_fn=configure(train_config), on_evaluate_config_fn=configure(evaluate_config),
        fit_metrics_aggregation_fn=log.weighted(aggregation.train_metrics),
        evaluate_metrics_aggregation_fn=log.weighted(aggregation.evaluate_metrics))
    legacy = LegacyContext(context=context, config=ServerConfig(num_rounds=config.num_rounds,
                                                                round_timeout=config.round_timeout),
                           strategy=strategy)
    workflow = SecAggPlusWorkflow(num_shares=_shares(config.secagg_num_shares),
                                  reconstruction_threshold=_shares(config.secagg_reconstruction_threshold),
                                  max_weight=config.secagg_max_weight, timeout=config.round_timeout)
    record(0, list(reference.values()))  # the initial model, as the message API's start evaluates it first
    DefaultWorkflow(fit_workflow=workflow, evaluate_workflow=evaluate_then_record)(grid, legacy)
