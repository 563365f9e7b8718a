"""The FLAME protocol as a Flower ServerApp, the aggregator's default (`server_app`).

A strategy by name runs its rounds; after each one the global model is checkpointed and, with
`evaluation`, judged centrally (offline RMSE on held-out bags, online rollouts in validation
environments); at the end the best round on validation is rolled out on test. The run config
keys are FlameConfig's fields (see flame_server/flame_config.py).
"""

from __future__ import annotations

import functools

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context
from flwr.serverapp import Grid, ServerApp
from rclpy.logging import get_logger

from flame_learning.evaluation import CentralEvaluator
from flame_server.flame_config import FlameConfig
from flame_server.run_writer import RunWriter
from flame_server.strategies import build_strategy
from flame_transport.flower_compat import observe_aggregation
from flame_transport.loading import load_object
from flame_transport.node_runner import StartupError

app = ServerApp()
logger = get_logger("flame_server_app")


def _initial_model(config: FlameConfig):
    """The model factory and the initial model; a bad `model` or `model_args` is a StartupError."""
    try:
        make_model = functools.partial(load_object(config.model, "model"), **config.model_args)
        model = make_model()
    except (ValueError, TypeError) as err:
        raise StartupError(str(err)) from None
    if not isinstance(model, torch.nn.Module):
        raise StartupError(f"model '{config.model}' returned {type(model).__name__}, not a torch.nn.Module")
    return make_model, model


@app.main()
def main(grid: Grid, context: Context) -> None:
    config = FlameConfig.from_run_config(context.run_config)
    try:
        strategy = build_strategy(config.strategy, min_clients=config.min_clients,
                                  fraction_train=config.fraction_train, fraction_evaluate=config.fraction_evaluate,
                                  extra=config.strategy_args)
        watched, aggregation = observe_aggregation(strategy)
    except (ValueError, TypeError) as err:
        raise StartupError(str(err)) from None
    make_model, model = _initial_model(config)
    evaluator = CentralEvaluator(config.evaluation, make_model, log=logger.info) if config.evaluation else None
    writer = RunWriter(config.run_dir, context.run_id, config.strategy, config.num_rounds, grid, aggregation,
                       evaluator, logger)
    logger.info(f"run {context.run_id}: {type(strategy).__name__}, {config.num_rounds} round(s), "
                f"waiting for {config.min_clients} client(s); writing to {config.run_dir}")
    watched.start(grid=grid, initial_arrays=ArrayRecord(model.state_dict()), num_rounds=config.num_rounds,
                  timeout=config.round_timeout, train_config=ConfigRecord(config.train_config),
                  evaluate_config=ConfigRecord(config.evaluate_config), evaluate_fn=writer.end_of_round)
    writer.finish()
