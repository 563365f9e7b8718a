"""The aggregator node: registers robot clients and runs a stock Flower strategy over ROS 2.

    ./flame run flame_server aggregator --ros-args -p strategy:=fedavg -p num_rounds:=3 \
        -p min_clients:=3 -p run_dir:=/tmp/run
"""

from __future__ import annotations

import functools
import json
import random
import sys
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from flwr.app import ArrayRecord, ConfigRecord, MetricRecord
from flwr.common.constant import SUPERLINK_NODE_ID
from flwr.supercore.task_identity import TaskIdentity
from rclpy.action import ActionClient
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node

from flame_msgs.action import Instruction
from flame_msgs.msg import GlobalModel, Heartbeat, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_sim.pictures import save_gif
from flame_transport import names
from flame_transport.loading import load_object
from flame_transport.node_runner import StartupError, run_node

from .evaluation import CentralEvaluator, EvaluationConfig, best_round, summary
from .registry import ClientEntry, ClientRegistry, node_id_for
from .ros_grid import RosGrid
from .run_store import RunStore
from .strategies import build_strategy


@dataclass(frozen=True)
class AggregatorConfig:
    strategy: str
    strategy_args: dict
    num_rounds: int
    min_clients: int
    fraction_train: float
    fraction_evaluate: float
    round_timeout: float
    heartbeat_timeout: float
    model: str
    model_args: dict
    run_dir: Path
    run_id: int
    seed: int
    train_config: dict
    evaluate_config: dict
    evaluation: EvaluationConfig | None


def _json_object(name: str, text: str) -> dict:
    try:
        value = json.loads(text or "{}")
    except json.JSONDecodeError as err:
        raise StartupError(f"parameter '{name}' is not valid JSON: {err}") from None
    if not isinstance(value, dict):
        raise StartupError(f"parameter '{name}' must be a JSON object, got {type(value).__name__}")
    return value


class AggregatorNode(Node):
    def __init__(self, **node_options):
        super().__init__("aggregator", **node_options)
        self.config = self._read_parameters()
        try:
            self.strategy = build_strategy(
                self.config.strategy, min_clients=self.config.min_clients,
                fraction_train=self.config.fraction_train, fraction_evaluate=self.config.fraction_evaluate,
                extra=self.config.strategy_args)
            self.make_model = functools.partial(load_object(self.config.model, "model"), **self.config.model_args)
            self.model = self.make_model()
        except (ValueError, TypeError) as err:
            raise StartupError(str(err)) from None
        if not isinstance(self.model, torch.nn.Module):
            raise StartupError(f"model '{self.config.model}' returned {type(self.model).__name__}, "
                                 "not a torch.nn.Module")
        self.registry = ClientRegistry(self.config.heartbeat_timeout)
        self.actions_group = MutuallyExclusiveCallbackGroup()  # see RosGrid: sends must not interleave
        self.create_service(RegisterClient, names.register_service(self.get_fully_qualified_name()),
                            self._on_register)
        self.create_subscription(Heartbeat, names.heartbeat_topic(self.get_fully_qualified_name()),
                                 self._on_heartbeat, names.HEARTBEAT_QOS)
        self.model_publisher = self.create_publisher(
            GlobalModel, names.model_topic(self.get_fully_qualified_name()), names.MODEL_QOS)
        self.verdict_publisher = self.create_publisher(
            UpdateVerdict, names.verdict_topic(self.get_fully_qualified_name()), names.VERDICT_QOS)

    # -- parameters ----------------------------------------------------------------------
    def _read_parameters(self) -> AggregatorConfig:
        p = {
            "strategy": "fedavg", "strategy_args": "{}", "num_rounds": 3, "min_clients": 2,
            "fraction_train": 1.0, "fraction_evaluate": 1.0, "round_timeout": 120.0,
            "heartbeat_timeout": 10.0, "model": "flame_client.policy:make_policy", "model_args": "{}",
            "run_dir": "", "run_id": 0, "seed": 0, "train_config": "{}", "evaluate_config": "{}",
            "evaluation": "",
        }
        values = {k: self.declare_parameter(k, v).value for k, v in p.items()}
        if values["num_rounds"] < 1:
            raise StartupError(f"num_rounds must be at least 1, got {values['num_rounds']}")
        if values["min_clients"] < 1:
            raise StartupError(f"min_clients must be at least 1, got {values['min_clients']}")
        for name in ("round_timeout", "heartbeat_timeout"):
            if not values[name] > 0:
                raise StartupError(f"{name} must be positive (seconds), got {values[name]}")
        for name in ("fraction_train", "fraction_evaluate"):
            if not 0.0 <= values[name] <= 1.0:
                raise StartupError(f"{name} must lie in [0, 1], got {values[name]}")
        run_dir = Path(values["run_dir"] or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
        run_id = values["run_id"] or uuid.uuid4().int >> 65
        try:
            evaluation = (EvaluationConfig.from_json(_json_object("evaluation", values["evaluation"]))
                          if values["evaluation"] else None)
        except ValueError as err:
            raise StartupError(str(err)) from None
        return AggregatorConfig(
            strategy=values["strategy"], strategy_args=_json_object("strategy_args", values["strategy_args"]),
            num_rounds=values["num_rounds"], min_clients=values["min_clients"],
            fraction_train=values["fraction_train"], fraction_evaluate=values["fraction_evaluate"],
            round_timeout=values["round_timeout"], heartbeat_timeout=values["heartbeat_timeout"],
            model=values["model"], model_args=_json_object("model_args", values["model_args"]), run_dir=run_dir, run_id=run_id, seed=values["seed"],
            train_config=_json_object("train_config", values["train_config"]),
            evaluate_config=_json_object("evaluate_config", values["evaluate_config"]),
            evaluation=evaluation,
        )

    # -- fleet ---------------------------------------------------------------------------
    def _on_register(self, request, response):
        if not request.client_id:
            response.accepted, response.reason = False, "client_id is empty"
            return response
        node_id = node_id_for(request.client_id)
        entry = ClientEntry(
            client_id=request.client_id, node_id=node_id, task=request.task, env_id=request.env_id,
            num_samples=request.num_samples, instruction_action=request.instruction_action,
            action_client=ActionClient(self, Instruction, request.instruction_action,
                                       callback_group=self.actions_group))
        previous = self.registry.add(entry)
        if previous is not None:
            previous.action_client.destroy()
        self.get_logger().info(
            f"{'re-' if previous else ''}registered '{request.client_id}' (node {node_id}, "
            f"task '{request.task}', env {request.env_id}, {request.num_samples} samples) "
            f"-> {len(self.registry)} client(s)")
        response.accepted, response.node_id, response.run_id = True, node_id, self.config.run_id
        response.model_topic = names.model_topic(self.get_fully_qualified_name())
        return response

    def _on_progress(self, client_id: str, feedback) -> None:
        self._progress[client_id] = {"stage": feedback.stage, "epoch": feedback.epoch,
                                     "total_epochs": feedback.total_epochs, "loss": feedback.loss,
                                     "fraction": feedback.progress}
        self._progress_changed = True
        self._log_progress(client_id, feedback)

    def _clear_progress(self) -> None:
        self._progress.clear()
        self._progress_changed = True

    def _write_progress(self, store: RunStore) -> None:
        """The clients' latest feedback in the running round, for dashboards such as `flame demo`."""
        if not self._progress_changed:
            return
        self._progress_changed = False
        store.save_json(store.run_dir / "progress.json", {"time": time.time(), "clients": dict(self._progress)})

    def _log_progress(self, client_id: str, feedback) -> None:
        detail = f" epoch {feedback.epoch}/{feedback.total_epochs}" if feedback.total_epochs else ""
        if feedback.loss == feedback.loss:  # not NaN
            detail += f" loss {feedback.loss:.4g}"
        self.get_logger().debug(f"{client_id}: {feedback.stage}{detail} ({feedback.progress:.0%})")

    def _on_heartbeat(self, msg: Heartbeat) -> None:
        self.registry.touch(msg.client_id)

    # -- federation ----------------------------------------------------------------------
    def run_federation(self) -> Path:
        cfg = self.config
        random.seed(cfg.seed)  # Flower samples clients with `random`
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        TaskIdentity.run_id, TaskIdentity.node_id, TaskIdentity.task_id = cfg.run_id, SUPERLINK_NODE_ID, 1
        strategy, model = self.strategy, self.model
        store = RunStore(cfg.run_dir)
        grid = RosGrid(self, self.registry, cfg.run_id, self.model_publisher, self.verdict_publisher,
                       self.actions_group)
        self._progress: dict[str, dict] = {}
        self._progress_changed = False
        grid.on_progress = self._on_progress
        self.create_timer(2.0, lambda: self._write_progress(store))
        evaluator = (CentralEvaluator(cfg.evaluation, self.make_model, log=self.get_logger().info)
                     if cfg.evaluation else None)
        recorder = RoundRecorder(strategy, grid, store, cfg, self.get_logger(), evaluator)
        recorder.on_round_end = self._clear_progress
        self.get_logger().info(f"run {cfg.run_id}: {type(strategy).__name__}, {cfg.num_rounds} round(s), "
                               f"waiting for {cfg.min_clients} client(s); writing to {cfg.run_dir}")
        result = strategy.start(
            grid=grid, initial_arrays=ArrayRecord(model.state_dict()), num_rounds=cfg.num_rounds,
            timeout=cfg.round_timeout, train_config=ConfigRecord(cfg.train_config),
            evaluate_config=ConfigRecord(cfg.evaluate_config), evaluate_fn=recorder.end_of_round)
        recorder.finish(result)
        return cfg.run_dir


class RoundRecorder:
    """Writes each round's global model and metrics; hooks the strategy without changing it."""

    def __init__(self, strategy, grid: RosGrid, store: RunStore, cfg: AggregatorConfig, logger,
                 evaluator: CentralEvaluator | None = None):
        self.store, self.grid, self.cfg, self.logger = store, grid, cfg, logger
        self.evaluator = evaluator
        self.central: dict[int, dict] = {}
        self.on_round_end = lambda: None
        self.train_metrics: dict[int, dict] = {}
        self.evaluate_metrics: dict[int, dict] = {}
        self.aggregate_s: dict[int, float] = {}
        self._round_started = time.monotonic()
        aggregate_train, aggregate_evaluate = strategy.aggregate_train, strategy.aggregate_evaluate

        def timed_aggregate_train(server_round, replies):
            t0 = time.perf_counter()
            arrays, metrics = aggregate_train(server_round, replies)
            self.aggregate_s[server_round] = time.perf_counter() - t0
            self.train_metrics[server_round] = dict(metrics) if metrics else {}
            return arrays, metrics

        def recorded_aggregate_evaluate(server_round, replies):
            metrics = aggregate_evaluate(server_round, replies)
            self.evaluate_metrics[server_round] = dict(metrics) if metrics else {}
            return metrics

        strategy.aggregate_train = timed_aggregate_train
        strategy.aggregate_evaluate = recorded_aggregate_evaluate

    def end_of_round(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        replies, pushes = self.grid.ledger.drain()
        wall = time.monotonic() - self._round_started
        self.store.save_model(server_round, arrays)
        if self.evaluator is not None:
            self.central[server_round] = self.evaluator.evaluate_round(arrays, server_round)
        self.store.save_metrics(server_round, {
            "round": server_round, "run_id": self.cfg.run_id, "strategy": self.cfg.strategy,
            "wall_s": wall, "aggregate_s": self.aggregate_s.get(server_round, 0.0),
            "train_metrics": self.train_metrics.get(server_round, {}),
            "evaluate_metrics": self.evaluate_metrics.get(server_round, {}),
            "replies": [asdict(r) for r in replies], "pushes": [asdict(p) for p in pushes],
            "central": self.central.get(server_round, {}), "evaluate_s": time.monotonic() - self._round_started - wall,
        })
        if server_round:
            accepted = sum(r.accepted for r in replies if r.message_type.startswith("train"))
            rejected = [f"{r.client_id}: {r.reason}" for r in replies if not r.accepted]
            self.logger.info(f"round {server_round}/{self.cfg.num_rounds} done in {wall:.2f} s: "
                             f"{accepted} update(s) aggregated, train {self.train_metrics.get(server_round)}, "
                             f"evaluate {self.evaluate_metrics.get(server_round)}"
                             + (f"; failed or rejected: {rejected}" if rejected else ""))
        self._round_started = time.monotonic()
        self.on_round_end()
        return MetricRecord(summary(self.central[server_round])) if server_round in self.central else None

    def finish(self, result) -> None:
        if self.evaluator is not None:
            self._evaluate_best_round()
        self.store.save_json(self.store.run_dir / "summary.json", {
            "run_id": self.cfg.run_id, "strategy": self.cfg.strategy, "num_rounds": self.cfg.num_rounds,
            "train_metrics": self.train_metrics, "evaluate_metrics": self.evaluate_metrics,
            "final_model": self.store.model_path(self.cfg.num_rounds).name,
        })

    def _evaluate_best_round(self) -> None:
        """FLAME's protocol: the round best on validation is the one reported on test."""
        best = best_round(self.central)
        self.logger.info(f"best round on validation: {best}; rolling it out on the test environments")
        state_dict = torch.load(self.store.model_path(best), weights_only=True)
        started = time.perf_counter()
        success, frames = self.evaluator.evaluate_test(state_dict)
        report = {"validation": self.central[best]["validation"],
                  "test": {**self.central[best]["test"], "success": success}}
        outcome = "success" if frames["success"] else "failure"
        gif = save_gif(frames.pop("images"), self.store.run_dir / f"best_policy_test_env{frames['env_id']}_{outcome}.gif")
        self.store.save_json(self.store.run_dir / "evaluation.json", {
            "best_round": best, "task": self.cfg.evaluation.task, "episodes_per_env": self.cfg.evaluation.episodes,
            "mode": self.cfg.evaluation.mode, "report": report, "summary": summary(report), "gif": gif.name,
            "gif_episode": frames,
            "test_rollout_s": time.perf_counter() - started})
        self.logger.info(f"test at round {best}: {summary(report)}")
        self.evaluator.close()


def _federate(node: AggregatorNode) -> None:
    run_dir = node.run_federation()
    node.get_logger().info(f"federation finished; results in {run_dir}")


def main() -> int:
    return run_node("aggregator", AggregatorNode, main_thread=_federate)


if __name__ == "__main__":
    sys.exit(main())
