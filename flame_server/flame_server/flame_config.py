"""The FLAME ServerApp's configuration: typed, with its defaults, read from Flower's run config.

Hosted by the aggregator node, the run config holds the node's `-p name:=value` parameters
(other than the node's own) and the entries of its `run_config` parameter; under Flower's own
engines it is the app's `--run-config`. Values are checked here, so a bad one stops the run
before it waits for any robot, with a message naming the parameter.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import MISSING, dataclass, field, fields

from flame_learning.evaluation import EvaluationConfig
from flame_transport.node_runner import StartupError
from flame_transport.parameters import ParameterSpec, fold_mappings, parse_json_object, typed_value

JSON_OBJECTS = ("strategy_args", "model_args", "train_config", "evaluate_config", "evaluation")


# What each field means: `aggregator --help` prints it.
DESCRIPTIONS = {
    "strategy": "a name of flame_server.strategies (fedavg, fedavgm, krum, ...), or 'module:Class'",
    "strategy_args": "the strategy's own keyword arguments",
    "num_rounds": "federated rounds to run",
    "min_clients": "Flower's min_available_nodes, min_train_nodes and min_evaluate_nodes",
    "min_replies": "updates a round must aggregate to count as whole (0: min_clients); see max_short_rounds",
    "max_short_rounds": "rounds allowed to aggregate fewer than min_replies updates; one more and the run fails",
    "fraction_train": "fraction of the clients sampled for training each round",
    "fraction_evaluate": "fraction of the clients sampled for evaluation each round",
    "round_timeout": "Flower's per-round reply timeout, seconds",
    "model": "'module:factory' of the initial torch model",
    "model_args": "the model factory's keyword arguments",
    "train_config": "sent to the clients with each training instruction (a Flower ConfigRecord)",
    "evaluate_config": "sent to the clients with each evaluation instruction (a Flower ConfigRecord)",
    "evaluation": "the central evaluation (flame_learning.evaluation.EvaluationConfig); none if not given",
    "run_dir": "checkpoints and records (the aggregator sets it from its own run_dir)",
    "overwrite": "start over in a run_dir that holds another, a finished or an unresumable run: its records go",
    "dp_clipping_norm": "differential privacy: every robot's update clipped to this L2 norm (0: none); its robots "
                        "need client_mods:=train=flwr.clientapp.mod:fixedclipping_mod (flame_server.privacy)",
    "dp_noise_multiplier": "differential privacy: Gaussian noise of this many clipping norms added to the sum of "
                           "the updates each round (needs dp_clipping_norm)",
    "secure_aggregation": "SecAgg+ around FedAvg: the aggregator sees only the sum of the updates; its robots host "
                          "flame_client.apps.bc_secagg:app (flame_server.secure_aggregation)",
    "secagg_num_shares": "secure aggregation: robots each robot's key is shared with, a number or a fraction "
                         "(at most 1) of the round's robots",
    "secagg_reconstruction_threshold": "secure aggregation: shares that rebuild a dropped robot's key, a number or "
                                       "a fraction (at most 1) of the shares",
    "secagg_max_weight": "secure aggregation: the largest sample count a robot's update is weighted by (more is "
                         "counted as this); larger costs quantisation precision",
}


@dataclass(frozen=True)
class FlameConfig:
    strategy: str = "fedavg"
    strategy_args: dict = field(default_factory=dict)
    num_rounds: int = 3
    min_clients: int = 2
    min_replies: int = 0
    max_short_rounds: int = 2
    fraction_train: float = 1.0
    fraction_evaluate: float = 1.0
    round_timeout: float = 120.0
    model: str = "flame_learning.policy:make_policy"
    model_args: dict = field(default_factory=dict)
    train_config: dict = field(default_factory=dict)
    evaluate_config: dict = field(default_factory=dict)
    evaluation: EvaluationConfig | None = None
    run_dir: str = "runs/flame"
    overwrite: bool = False
    dp_clipping_norm: float = 0.0
    dp_noise_multiplier: float = 0.0
    secure_aggregation: bool = False
    secagg_num_shares: float = 1.0
    secagg_reconstruction_threshold: float = 0.67
    secagg_max_weight: float = 10_000.0

    def __post_init__(self):
        if self.num_rounds < 1:
            raise StartupError(f"num_rounds must be at least 1, got {self.num_rounds}")
        if self.min_clients < 1:
            raise StartupError(f"min_clients must be at least 1, got {self.min_clients}")
        if self.min_replies < 0 or self.max_short_rounds < 0:
            raise StartupError(f"min_replies and max_short_rounds must be at least 0, got {self.min_replies} and "
                               f"{self.max_short_rounds}")
        if not self.round_timeout > 0:
            raise StartupError(f"round_timeout must be positive (seconds), got {self.round_timeout}")
        for name in ("fraction_train", "fraction_evaluate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise StartupError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("dp_clipping_norm", "dp_noise_multiplier"):
            if not 0.0 <= getattr(self, name) < float("inf"):
                raise StartupError(f"{name} must be a finite number at least 0, got {getattr(self, name)}")
        for name in ("secagg_num_shares", "secagg_reconstruction_threshold", "secagg_max_weight"):
            if not 0.0 < getattr(self, name) < float("inf"):
                raise StartupError(f"{name} must be a finite number above 0, got {getattr(self, name)}")
        if self.dp_noise_multiplier and not self.dp_clipping_norm:
            raise StartupError(f"dp_noise_multiplier {self.dp_noise_multiplier} needs dp_clipping_norm: noise is "
                               "scaled to the clipping norm")

    @classmethod
    def parameter_specs(cls) -> list[ParameterSpec]:
        """The fields as the aggregator's parameters (for its --help); a JSON object's default is {}."""
        return [ParameterSpec(f.name, _spec_default(f), DESCRIPTIONS[f.name], json_object=f.name in JSON_OBJECTS)
                for f in fields(cls)]

    @classmethod
    def from_run_config(cls, run_config: dict) -> FlameConfig:
        """From the run config; a JSON-object entry may also come as a mapping, or flattened into one
        entry per key (`strategy_args.beta`: a YAML mapping in a ROS params file, a TOML table in Flower's)."""
        run_config = fold_mappings(run_config, JSON_OBJECTS)
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(run_config) - set(known))
        if unknown:
            close = {name: difflib.get_close_matches(name, sorted(known), n=1) for name in unknown}
            hints = [f"{name} (did you mean {match[0]}?)" if match else name for name, match in close.items()]
            raise StartupError(f"unknown parameter(s) {', '.join(hints)}; the FLAME ServerApp takes: "
                               f"{', '.join(known)}")
        values = {}
        for name, value in run_config.items():
            f = known[name]
            values[name] = _typed(name, value, f.default_factory() if f.default_factory is not MISSING else f.default)
        if values.get("evaluation") is not None:
            try:
                values["evaluation"] = EvaluationConfig.from_json(values["evaluation"])
            except ValueError as err:
                raise StartupError(str(err)) from None
        return cls(**values)


def _spec_default(f):
    if f.name not in JSON_OBJECTS:
        return f.default
    return json.dumps(f.default_factory()) if f.default_factory is not MISSING else ""  # "": none given


def _typed(name: str, value, default):
    if name in JSON_OBJECTS:
        return _json_object(name, value)
    return typed_value(name, value, default)


def _json_object(name: str, value) -> dict | None:
    if isinstance(value, dict):
        return value
    if not isinstance(value, str):
        raise StartupError(f"parameter '{name}' must be a JSON object in a string, got {value!r}")
    if name == "evaluation" and not value:
        return None
    return parse_json_object(name, value)
