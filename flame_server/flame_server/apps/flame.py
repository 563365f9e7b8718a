"""The FLAME protocol as a Flower ServerApp, the aggregator's default (`server_app`).

A strategy by name runs its rounds; after each one the global model is checkpointed and, with
`evaluation`, judged centrally (offline RMSE on held-out bags, online rollouts in validation
environments); at the end the best round on validation is rolled out on test. The run config
keys are FlameConfig's fields (see flame_server/flame_config.py).

A run folder remembers its run: started again on it (after a crash), the app resumes after the
last round it recorded, with the strategy's state and the random generators as they were; a
folder of another configuration, of a finished run, or with rounds but nothing to resume them from
(a deleted or damaged resume.pkl or checkpoint) is refused with exit 2, nothing changed; with
`overwrite` the run starts over there. The run keeps its first process's run id.

With `secure_aggregation` the rounds are SecAgg+ around FedAvg (flame_server.secure_aggregation), recorded
and evaluated the same way; such a run cannot be resumed.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict
from pathlib import Path

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import DifferentialPrivacyClientSideFixedClipping
from rclpy.logging import get_logger

from flame_learning.checkpoints import MODEL_ARGS_KEY, POLICY_FACTORY, model_path, model_spec
from flame_learning.evaluation import CentralEvaluator
from flame_learning.policy import PolicyConfig
from flame_learning.training import TrainConfig
from flame_server import privacy, secure_aggregation
from flame_server.flame_config import FlameConfig
from flame_server.run_records import (
    ResumeState,
    RunIdentity,
    RunSummary,
    load_model,
    recorded_rounds,
    remove_orphaned_temporaries,
)
from flame_server.run_writer import RunWriter
from flame_server.strategies import build_strategy, infeasibility
from flame_transport.errors import short
from flame_transport.flower_compat import (
    AggregationLog,
    continue_rounds,
    observe_aggregation,
    restore_strategy,
    strategy_state,
)
from flame_transport.loading import load_object
from flame_transport.node_runner import StartupError
from flame_transport.provenance import provenance

app = ServerApp()
logger = get_logger("flame_server_app")
APP = "flame_server.apps.flame:app"
NOT_IDENTITY = ("run_dir", "overwrite")  # where and how a run starts, not which run it is
START_OVER_HINT = "start over there with -p overwrite:=true (its records are removed)"
START_OVER = f"nothing was changed; {START_OVER_HINT}, or give this run a folder of its own"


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


def _run_to_resume(config: FlameConfig, run_id: int) -> tuple[ResumeState | None, int]:
    """What the run folder holds: nothing to resume, a run to go on with (its state and run id), or one
    to leave alone (a StartupError saying why and how to start over)."""
    run_dir = Path(config.run_dir)
    for orphan in remove_orphaned_temporaries(run_dir):
        logger.info(f"removed {orphan.name}, a file whose writer was killed mid-write")
    settings = _identity_settings(config)
    identity = RunIdentity(APP, settings, provenance(), run_id)
    found = RunIdentity.load(run_dir)
    if found is not None and config.overwrite:
        removed = _remove_run(run_dir)
        logger.warning(f"overwrite: removed the run in {run_dir} ({removed} file(s)); starting over")
        found = None
    if found is None:
        rounds = recorded_rounds(run_dir)
        if rounds:
            raise StartupError(f"run_dir {run_dir} holds round records ({_span(rounds)}) but no {RunIdentity.FILE}; "
                               f"{START_OVER}")
        identity.save(run_dir)
        return None, run_id
    found.config = _with_knob_defaults(found.config)
    differences = found.differences(identity, defaults=_identity_settings(FlameConfig()))
    if differences:
        raise StartupError(f"run_dir {run_dir} holds another run ({'; '.join(differences)}); "
                           f"give this run a folder of its own, or {START_OVER_HINT}")
    if (run_dir / RunSummary.FILE).is_file():
        raise StartupError(f"run_dir {run_dir} holds a finished run; it is not overwritten (give this run a "
                           f"folder of its own, or {START_OVER_HINT})")
    try:
        resume = ResumeState.load(run_dir)
    except ValueError as err:
        raise StartupError(f"{err}; {START_OVER}") from None
    rounds = [r for r in recorded_rounds(run_dir) if r > 0]
    if resume is None and rounds:
        raise StartupError(f"run_dir {run_dir} holds rounds {_span(rounds)} but no {ResumeState.FILE} to go on "
                           f"from; {START_OVER}")
    if resume is not None:
        try:
            load_model(run_dir, resume.round)
        except Exception as err:  # noqa: BLE001 - missing, truncated or not a state_dict: torch's many errors
            raise StartupError(f"{model_path(run_dir, resume.round)}, the model to resume from, cannot be read "
                               f"({type(err).__name__}: {short(str(err), 120)}); {START_OVER}") from None
    return resume, found.run_id if found.run_id is not None else run_id


def _identity_settings(config: FlameConfig) -> dict:
    return _with_knob_defaults(json.loads(json.dumps({k: v for k, v in asdict(config).items()
                                                      if k not in NOT_IDENTITY})))


def _with_knob_defaults(settings: dict) -> dict:
    """The settings with every knob of the BC policy and of the train config that they do not name at its
    default: a run begun before a knob existed goes on after it, and a run naming a default is the run
    leaving it out."""
    settings = dict(settings)
    if settings.get("model") == POLICY_FACTORY and isinstance(settings.get("model_args"), dict):
        settings["model_args"] = {**PolicyConfig().to_json(), **settings["model_args"]}
    if isinstance(settings.get("train_config"), dict):
        settings["train_config"] = {**TrainConfig().to_flower(), **settings["train_config"]}
    return settings


def _span(rounds: list[int]) -> str:
    return f"{rounds[0]}–{rounds[-1]}" if len(rounds) > 1 else str(rounds[0])


def _remove_run(run_dir: Path) -> int:
    files = [p for pattern in RunIdentity.RUN_FILES for p in run_dir.glob(pattern)]
    for path in files:
        path.unlink()
    return len(files)


def _with_differential_privacy(strategy, config: FlameConfig):
    """Flower's client-side fixed clipping around the strategy (flame_server.privacy); its noise is scaled to the
    robots sampled each round."""
    sampled = getattr(strategy, "min_train_nodes", config.min_clients)
    logger.info(f"differential privacy: updates clipped to {config.dp_clipping_norm:g} on the robots, noise "
                f"multiplier {config.dp_noise_multiplier:g} over {sampled} robots a round; epsilon "
                f"{privacy.epsilon(config.dp_noise_multiplier, config.num_rounds):.3g} at delta "
                f"{privacy.DEFAULT_DELTA:g} after {config.num_rounds} round(s)")
    return DifferentialPrivacyClientSideFixedClipping(strategy, noise_multiplier=config.dp_noise_multiplier,
                                                      clipping_norm=config.dp_clipping_norm,
                                                      num_sampled_clients=sampled)


@app.main()
def main(grid: Grid, context: Context) -> None:
    config = FlameConfig.from_run_config(context.run_config)
    if config.secure_aggregation:
        _main_secure(grid, context, config)
        return
    try:
        strategy = build_strategy(config.strategy, min_clients=config.min_clients,
                                  fraction_train=config.fraction_train, fraction_evaluate=config.fraction_evaluate,
                                  extra=config.strategy_args)
    except ValueError as err:
        raise StartupError(str(err)) from None
    if config.dp_clipping_norm:
        strategy = _with_differential_privacy(strategy, config)
    make_model, model = _initial_model(config)
    Path(config.run_dir).mkdir(parents=True, exist_ok=True)
    resume, run_id = _run_to_resume(config, context.run_id)
    if resume is not None:
        strategy = restore_strategy(resume.strategy)
    try:
        watched, aggregation = observe_aggregation(strategy)
    except TypeError as err:
        raise StartupError(str(err)) from None
    evaluator = CentralEvaluator(config.evaluation, make_model, log=logger.info) if config.evaluation else None
    writer = RunWriter(config.run_dir, run_id, config.strategy, config.num_rounds, grid, aggregation,
                       evaluator, logger, model_spec(config.model, config.model_args))
    writer.on_round_recorded = lambda r: ResumeState.capture(r, strategy_state(watched)).save(config.run_dir)
    writer.explain_unchanged = functools.partial(infeasibility, strategy)
    writer.min_replies, writer.max_short_rounds = config.min_replies or config.min_clients, config.max_short_rounds
    # The model's arguments travel with it, so a robot builds the network the weights are for.
    shape = {MODEL_ARGS_KEY: json.dumps(config.model_args)}
    train_config = ConfigRecord({**config.train_config, **shape})
    evaluate_config = ConfigRecord({**config.evaluate_config, **shape})
    if resume is None:
        logger.info(f"run {run_id}: {type(strategy).__name__} {config.strategy_args}, "
                    f"{config.num_rounds} round(s), "
                    f"waiting for {config.min_clients} client(s); writing to {config.run_dir}")
        watched.start(grid=grid, initial_arrays=ArrayRecord(model.state_dict()), num_rounds=config.num_rounds,
                      timeout=config.round_timeout, train_config=train_config, evaluate_config=evaluate_config,
                      evaluate_fn=writer.end_of_round)
    else:
        logger.info(f"resuming the run in {config.run_dir} after round {resume.round} of {config.num_rounds} "
                    f"(run {run_id}): {type(strategy).__name__}, waiting for {config.min_clients} client(s)")
        writer.restore(resume.round)
        resume.restore_random()
        continue_rounds(watched, grid, ArrayRecord(load_model(config.run_dir, resume.round)),
                        first_round=resume.round + 1, num_rounds=config.num_rounds, timeout=config.round_timeout,
                        train_config=train_config, evaluate_config=evaluate_config, evaluate_fn=writer.end_of_round)
    writer.finish()


def _main_secure(grid: Grid, context: Context, config: FlameConfig) -> None:
    """The run's rounds under SecAgg+ (flame_server.secure_aggregation)."""
    refusal = secure_aggregation.refusal(config)
    if refusal:
        raise StartupError(refusal)
    make_model, model = _initial_model(config)
    Path(config.run_dir).mkdir(parents=True, exist_ok=True)
    resume, run_id = _run_to_resume(config, context.run_id)
    if resume is not None:
        raise StartupError(f"run_dir {config.run_dir} holds a secure-aggregation run stopped after round "
                           f"{resume.round}; Flower's SecAgg+ workflow always begins at round 1, so it cannot go "
                           f"on: {START_OVER_HINT}")
    aggregation = AggregationLog()
    evaluator = CentralEvaluator(config.evaluation, make_model, log=logger.info) if config.evaluation else None
    writer = RunWriter(config.run_dir, run_id, config.strategy, config.num_rounds, grid, aggregation,
                       evaluator, logger, model_spec(config.model, config.model_args))
    writer.min_replies, writer.max_short_rounds = config.min_replies or config.min_clients, config.max_short_rounds
    shape = {MODEL_ARGS_KEY: json.dumps(config.model_args)}
    logger.info(f"run {run_id}: SecAgg+ around FedAvg, {config.num_rounds} round(s), waiting for "
                f"{config.min_clients} client(s) hosting {secure_aggregation.CLIENT_APP}; writing to {config.run_dir}")
    secure_aggregation.run_rounds(grid, context, config, model, writer, aggregation,
                                  {**config.train_config, **shape}, {**config.evaluate_config, **shape},
                                  say=logger.info)
    writer.finish()
