"""Benchmark presets: how big a FLAME run is (docs/ARCHITECTURE.md, "Presets and knobs"; "Evaluation" for
the paper's own setup).

A preset is composed of typed parts, each declaring its knobs once (flame_learning.knobs): the fleet
and the attack here, the policy, local training and the evaluation protocol beside the code they set.
Its flat view (`settings`, the run folder's preset.json) names every knob once, and `with_overrides`
takes those names: the command line's flags and an experiment's axes come from the same declarations.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from flame_client.attacks import ATTACKS, NO_ATTACK, Attack
from flame_learning.devices import DEVICES
from flame_learning.evaluation import VALIDATION_START, EvaluationProtocol
from flame_learning.knobs import Knob, at_least, check_knobs, knob, knob_values, knobs, non_negative_finite
from flame_learning.policy import NO_OBJECTS, PolicyConfig
from flame_learning.training import TrainConfig

# The methods as the paper describes them, where Flower's defaults would run another method: a strategy
# picked by name gets these arguments unless the run gives its own (docs/ARCHITECTURE.md, "Methods").
METHOD_ARGS = {
    # Flower's FedAvgM defaults to server_momentum 0, which is FedAvg; the paper's FedAvgM is far from
    # FedAvg, so it had momentum: 0.9, Hsu et al.'s and the usual choice (the paper gives no value).
    "fedavgm": {"server_momentum": 0.9},
    # The paper's FedOpt is "an adaptive server optimiser such as Adam". Flower's eta 0.1 (with tau 1e-3)
    # takes server steps about 10x FedAvg's for updates of ~1e-3 a weight; 1e-2 keeps them alike.
    "fedadam": {"eta": 1e-2},
}


@dataclass(frozen=True)
class FleetConfig:
    """Who federates, and for how long."""

    clients: int = knob(400, f"number of robots, one training environment each (env ids 0..N-1; at most the "
                        f"{VALIDATION_START} training environments)", **at_least(1), axis=True)
    clients_per_round: int = knob(20, "robots sampled for training (and local evaluation) every round",
                                  **at_least(1))
    demos_per_client: int = knob(100, "demonstrations per robot (one is held out for local validation)",
                                 flag="demos", **at_least(2), axis=True)
    rounds: int = knob(30, "aggregation rounds", **at_least(1), axis=True)
    round_timeout: float = knob(3600.0, "seconds the aggregator waits for a round's replies",
                                valid=lambda v: v > 0, expect="above 0")
    # 0: every robot its own process; N: robots hosted N to a fleet-host process (flame_client fleet)
    robots_per_host: int = knob(0, "robots per fleet-host process (0: a process per robot)", **at_least(0))
    device: str = knob("auto", "where torch runs, for the robots' training and the central evaluation: auto (CUDA "
                       "where torch sees a GPU, else the CPU), cpu or cuda", choices=DEVICES)

    def __post_init__(self):
        check_knobs(self)  # what ties knobs of several parts together, Preset checks


ATTACK_HELP = ("none; sign_flip (trains, sends global - scale x update); noise (trains, sends global + "
               "Gaussian noise scale x the update's std); free_rider (sends the global model back untrained); "
               "label_shuffle (trains on its demonstrations with the actions permuted)")


@dataclass(frozen=True)
class ByzantineConfig:
    """Byzantine robots (flame_client.attacks): `attackers` of the robots, the last ones, carry out `attack`."""

    attack: str = knob(NO_ATTACK, f"what the attacking robots do: {ATTACK_HELP}", choices=(NO_ATTACK, *ATTACKS))
    attackers: int = knob(0, "how many robots attack (the last ones)", **at_least(0))
    # Where the attack takes a scale; None: the attack's default.
    attack_scale: float | None = knob(None, "the attack's scale, for sign_flip (default 4) and noise (default 10)",
                                      kind=float)

    def __post_init__(self):
        check_knobs(self)  # what ties knobs of several parts together, Preset checks

    @property
    def spec(self) -> Attack | None:
        return None if self.attack == NO_ATTACK else Attack(self.attack, self.attack_scale)


@dataclass(frozen=True)
class PrivacyConfig:
    """Client-level differential privacy (flame_server.privacy): Flower's client-side fixed clipping; and
    secure aggregation (flame_server.secure_aggregation): SecAgg+ around FedAvg."""

    dp_clip: float = knob(0.0, "clip every robot's update to this L2 norm on the robot (0: no differential "
                          "privacy)", **non_negative_finite())
    dp_noise: float = knob(0.0, "Gaussian noise added to the sum of the updates, in clipping norms (needs "
                           "--dp-clip)", **non_negative_finite(), axis=True)
    secure_aggregation: str = knob("off", "on: SecAgg+ around FedAvg, the aggregator sees only the sum of the "
                                   "robots' updates (with strategy fedavg, no --dp-clip, no attackers)",
                                   flag="secure-aggregation", choices=("off", "on"), axis=True)

    def __post_init__(self):
        check_knobs(self)
        if self.dp_noise and not self.dp_clip:
            raise ValueError(f"dp_noise {self.dp_noise} needs dp_clip: the noise is scaled to the clipping norm")


# The parts of a preset, by attribute; every knob of every part has a name of its own.
PARTS = {"fleet": FleetConfig, "policy": PolicyConfig, "train": TrainConfig, "evaluation": EvaluationProtocol,
         "byzantine": ByzantineConfig, "privacy": PrivacyConfig}
PART_OF = {k.name: part for part, config_type in PARTS.items() for k in knobs(config_type)}
RUN_FIELDS = ("name", "task", "strategy", "strategy_args")  # the preset's own settings, beside its parts' knobs
# Knobs `./flame experiment` sweeps with a flag of its own (--attacks: an axis that pairs each attacked cell
# with its clean one).
SWEPT_BY_HAND = ("attack",)


def all_knobs() -> list[Knob]:
    return [k for config_type in PARTS.values() for k in knobs(config_type)]


def default_settings() -> dict:
    """Every knob at its declared default (what a run recorded before a knob existed had)."""
    return {k.name: k.default for k in all_knobs()}


@dataclass(frozen=True)
class Preset:
    name: str
    task: str
    strategy: str
    fleet: FleetConfig
    policy: PolicyConfig
    train: TrainConfig
    evaluation: EvaluationProtocol
    byzantine: ByzantineConfig = field(default_factory=ByzantineConfig)
    privacy: PrivacyConfig = field(default_factory=PrivacyConfig)
    strategy_args: str = "{}"  # JSON: the strategy's own arguments (e.g. FedAvgM's server_momentum)

    def settings(self) -> dict:
        """The flat view: the run's own fields and every part's knobs, by name (a run folder's preset.json)."""
        flat = {name: getattr(self, name) for name in RUN_FIELDS}
        for part in PARTS:
            flat.update(knob_values(getattr(self, part)))
        return flat

    @classmethod
    def from_settings(cls, settings: dict) -> Preset:
        """From `settings`' flat dict; a ValueError names every bad value, in the preset's words."""
        unknown = sorted(set(settings) - set(RUN_FIELDS) - set(PART_OF))
        if unknown:
            raise ValueError(f"unknown preset setting(s) {', '.join(unknown)}")
        bad = _bad_settings({**default_settings(), **settings})
        if bad:
            raise ValueError(f"preset '{settings.get('name')}': bad value for {', '.join(bad)}: {settings}")
        parts = {part: config_type(**{k: v for k, v in settings.items() if PART_OF.get(k) == part})
                 for part, config_type in PARTS.items()}
        return cls(**{k: settings[k] for k in RUN_FIELDS if k in settings}, **parts)

    @property
    def train_envs(self) -> list[int]:
        return list(range(self.fleet.clients))

    @property
    def attacker_envs(self) -> list[int]:
        """The robots (by env id) that attack: the last `attackers` ones, so a run's honest robots are
        the same whatever the attack."""
        return self.train_envs[len(self.train_envs) - self.byzantine.attackers:]

    def with_overrides(self, **overrides) -> Preset:
        """This preset with some settings changed, by their flat names (None: unchanged). A strategy
        named here gets METHOD_ARGS for it, under the strategy_args given (which win key by key)."""
        given = {k: v for k, v in overrides.items() if v is not None}
        unknown = sorted(set(given) - set(RUN_FIELDS) - set(PART_OF))
        if unknown:
            raise ValueError(f"unknown preset setting(s) {', '.join(unknown)}")
        if "strategy" in given or "strategy_args" in given:
            strategy = given.get("strategy", self.strategy)
            own = given.get("strategy_args", self.strategy_args if "strategy" not in given else "{}")
            if _is_json_object(own):  # otherwise from_settings names it
                own = json.dumps({**METHOD_ARGS.get(strategy.lower(), {}), **json.loads(own)})
            given["strategy_args"] = own
        if "clients" in given and "clients_per_round" not in given:
            fleet = self.fleet
            given["clients_per_round"] = min(fleet.clients_per_round, given["clients"]) \
                if fleet.clients_per_round < fleet.clients else given["clients"]
        return Preset.from_settings({**self.settings(), **given})


def add_knob_options(parser, sweep: bool = False) -> None:
    """A --flag for every knob the command line offers, with its help, type and choices; with `sweep`
    (`./flame experiment`) an axis knob takes several values, which make an ablation axis. A flag left
    out keeps the preset's value (None)."""
    for k in all_knobs():
        if not k.cli or (sweep and k.name in SWEPT_BY_HAND):
            continue
        several = sweep and k.axis
        # Choices are the preset's to check, so a bad one is named as every other bad value is.
        parser.add_argument(k.option, dest=k.name, type=k.kind, default=None, nargs="+" if several else None,
                            metavar="{" + ",".join(k.choices) + "}" if k.choices else k.kind.__name__.upper(),
                            help=k.help + ("; several values make an axis" if several else ""))


def knob_overrides(args, sweep: bool = False) -> dict:
    """The single-valued knobs the command line set (add_knob_options' flags), for with_overrides."""
    return {k.name: getattr(args, k.name) for k in all_knobs()
            if k.cli and not (sweep and (k.axis or k.name in SWEPT_BY_HAND)) and hasattr(args, k.name)}


def axis_knobs() -> dict[str, Knob]:
    """The knobs an experiment may sweep, by axis name (`demos`, `image_size`, ...)."""
    return {k.axis_name: k for k in all_knobs() if k.axis and k.cli}


def _bad_settings(settings: dict) -> list[str]:
    """The settings (flat, every one given) that are bad, each with what it should be: each knob's own
    declaration, then what ties several together."""
    bad = [f"{k.name} ({k.expectation})" for k in all_knobs() if not k.accepts(settings[k.name])]
    if not _is_json_object(settings.get("strategy_args", "{}")):
        bad.append("strategy_args (a JSON object)")
    clients, attack = settings["clients"], settings["attack"]
    if isinstance(clients, int) and clients > VALIDATION_START:
        bad.append(f"clients (at most the {VALIDATION_START} training environments)")
    if isinstance(clients, int) and settings["clients_per_round"] > clients:
        bad.append("clients_per_round (at most clients)")
    if settings["attackers"] != 0 if attack == NO_ATTACK else not 1 <= settings["attackers"] <= clients:
        bad.append("attackers (0 without an attack, 1..clients with one)")
    if attack in ATTACKS:
        try:
            Attack(attack, settings["attack_scale"])
        except ValueError as err:
            bad.append(f"attack_scale ({err})")
    elif settings["attack_scale"] is not None:
        bad.append("attack_scale (given without an attack)")
    if settings["aux_scenes"] and settings["aux_objects"] == NO_OBJECTS:
        bad.append("aux_scenes (0 without an object head; --aux-objects tcp_offset trains one on them)")
    if settings["aux_objects"] != NO_OBJECTS and not settings["aux_scenes"]:
        bad.append("aux_scenes (at least 1 with an object head: the head learns from them)")
    if settings["aux_pretrain_epochs"] and not settings["aux_scenes"]:
        bad.append("aux_pretrain_epochs (0 without scenes: robots pretrain on their aux_scenes)")
    if settings["aux_pretrain_epochs"] and settings["clients_per_round"] != clients:
        bad.append("aux_pretrain_epochs (0 unless every robot trains every round: robots pretrain in round 1)")
    if settings["secure_aggregation"] == "on":
        if settings["strategy"] != "fedavg":
            bad.append("strategy (fedavg with secure aggregation: the aggregator sees only the sum of the updates)")
        if settings["dp_clip"]:
            bad.append("dp_clip (0 with secure aggregation: the two are not offered together yet)")
        if settings["attackers"]:
            bad.append("attackers (0 with secure aggregation: the attacks are the message-API ClientApp's)")
    return bad


def _is_json_object(text: str) -> bool:
    try:
        return isinstance(json.loads(text), dict)
    except (json.JSONDecodeError, TypeError):
        return False


def _preset(name: str, **settings) -> Preset:
    return Preset.from_settings({"name": name, **settings})


PRESETS = {
    # CI: every stage runs once, on the smallest data that still has a validation split.
    "smoke": _preset("smoke", task="close_box", strategy="fedavg", clients=2, clients_per_round=2, demos_per_client=2,
                     eval_demos=1, rounds=2, local_epochs=1, batch_size=32, learning_rate=1e-3, weight_decay=1e-5,
                     image_size=64, validation_envs=1, test_envs=1, rollouts_per_env=1),
    # `./flame demo`: long enough to show learning on 2 CPU cores, judged by the paper's protocol (10
    # validation and 10 test environments × 5 rollouts of up to 300 steps, 10 held-out demonstrations each).
    "default": _preset("default", task="close_box", strategy="fedavg", clients=8, clients_per_round=8,
                       demos_per_client=10, eval_demos=10, rounds=8, local_epochs=5, batch_size=32,
                       learning_rate=1e-3, weight_decay=1e-5, image_size=64, validation_envs=10, test_envs=10,
                       rollouts_per_env=5),
    # Byzantine robots measured (docs/results/byzantine.md): 8 robots, all sampled every round, so a
    # robust strategy sees every attacker; run with --attack/--attacks and --attackers.
    "byzantine": _preset("byzantine", task="close_box", strategy="fedavg", clients=8, clients_per_round=8,
                         demos_per_client=5, eval_demos=2, rounds=5, local_epochs=2, batch_size=32,
                         learning_rate=1e-3, weight_decay=1e-5, image_size=64, validation_envs=3, test_envs=10,
                         rollouts_per_env=1),
    # The paper's fleet shape (400 robots, 20 per round) with little work per robot: fleet hosts of 100.
    "fleet": _preset("fleet", task="close_box", strategy="fedavg", clients=400, clients_per_round=20,
                     demos_per_client=2, eval_demos=1, rounds=5, local_epochs=2, batch_size=32, learning_rate=1e-3,
                     weight_decay=1e-5, image_size=64, validation_envs=2, test_envs=5, rollouts_per_env=1,
                     robots_per_host=100),
    # The paper's setup, for a machine with a GPU (the fleet preset's machinery).
    "paper": _preset("paper", task="close_box", strategy="fedavg", clients=400, clients_per_round=20,
                     demos_per_client=100, eval_demos=10, rounds=30, local_epochs=50, batch_size=32,
                     learning_rate=1e-4, weight_decay=0.0, image_size=128, validation_envs=10, test_envs=10,
                     rollouts_per_env=5, round_timeout=86400.0, robots_per_host=100),
}

# What a run of each preset costs, recording included (measured on the project's 2-core machines);
# the help of `flame demo` and the README's preset table say the same.
WALL_TIMES = {
    "smoke": "about a minute (CI)",
    "default": "about 10 minutes on 2 cores from an empty bag folder, recording included",
    "byzantine": "about 3 minutes on 2 cores",
    "fleet": "about 12 minutes on 2 cores (400 robots in 4 processes)",
    "paper": "days on 2 CPU cores: for a machine with a GPU",
}
