"""Benchmark presets: how big a FLAME run is (docs/ARCHITECTURE.md, "Evaluation", for the paper's own setup)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace

from flame_client.attacks import ATTACKS, NO_ATTACK, Attack
from flame_learning.augmentation import AUGMENTATIONS, COMBINE, NO_AUGMENTATION, is_augmentation
from flame_learning.evaluation import BEST_ROUND_TIE_BREAKS
from flame_learning.policy import (GRIPPER_INPUTS, IMAGE_NORMS, IMAGE_POOLS, PAPER_GRIPPER_INPUT, PAPER_IMAGE_NORM,
                                   PAPER_IMAGE_POOL)
from flame_sim.envs import FLAME_ENVS_PER_TASK, HELD_OUT

VALIDATION_START = FLAME_ENVS_PER_TASK - 2 * HELD_OUT  # env 400: FLAME's first validation environment
TEST_START = FLAME_ENVS_PER_TASK - HELD_OUT            # env 410: the first test environment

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
class Preset:
    name: str
    task: str
    strategy: str
    clients: int              # robots, one training environment each (env ids 0..clients-1)
    clients_per_round: int    # sampled for training (and local evaluation) every round
    demos_per_client: int
    eval_demos: int           # demonstrations per validation/test environment (offline RMSE)
    rounds: int
    local_epochs: int
    batch_size: int
    learning_rate: float
    weight_decay: float
    image_size: int
    validation_envs: int      # from env 400
    test_envs: int            # from env 410
    rollouts_per_env: int     # online episodes per validation/test environment
    eval_mode: str = "inprocess"
    round_timeout: float = 3600.0
    strategy_args: str = "{}"  # JSON: the strategy's own arguments (e.g. FedAvgM's server_momentum)
    # Byzantine robots (flame_client.attacks): `attackers` of the robots, the last ones, carry out `attack`.
    attack: str = NO_ATTACK
    attackers: int = 0
    attack_scale: float | None = None  # where the attack takes a scale; None: the attack's default
    # 0: every robot its own process; N: robots hosted N to a fleet-host process (flame_client fleet)
    robots_per_host: int = 0
    eval_max_steps: int = 300    # per rollout, every task (ELSA's online evaluation)
    tie_break: str = "lowest_rmse"  # best round among equal validation success (lowest_rmse; first: ELSA's)
    # Beyond the paper: image augmentation in local training (flame_learning.augmentation); "none" is the paper's.
    augment: str = NO_AUGMENTATION
    # Beyond the paper: norms in the policy's image encoder (flame_learning.policy); "none" is the paper's.
    image_norm: str = PAPER_IMAGE_NORM
    # Beyond the paper: whether the policy sees the gripper flag (flame_learning.policy); "flag" is the paper's.
    gripper_input: str = PAPER_GRIPPER_INPUT
    # Beyond the paper: how the image encoder pools its feature maps (flame_learning.policy); "flatten" is the paper's.
    image_pool: str = PAPER_IMAGE_POOL
    # Beyond the paper: the fraction of training frames whose state is blanked (flame_learning.training); 0 is the paper's.
    state_dropout: float = 0.0

    def __post_init__(self):
        checks = {
            "clients": self.clients >= 1, "clients_per_round": 1 <= self.clients_per_round <= self.clients,
            "demos_per_client": self.demos_per_client >= 2,  # one held out for local validation
            "eval_demos": self.eval_demos >= 1, "rounds": self.rounds >= 1, "local_epochs": self.local_epochs >= 1,
            "clients (at most the 400 training environments)": self.clients <= VALIDATION_START,
            "validation_envs": 1 <= self.validation_envs <= HELD_OUT, "test_envs": 1 <= self.test_envs <= HELD_OUT,
            "rollouts_per_env": self.rollouts_per_env >= 1, "image_size": self.image_size % 8 == 0,
            "robots_per_host": self.robots_per_host >= 0, "eval_max_steps": self.eval_max_steps >= 1,
            "learning_rate (a finite number above 0)": math.isfinite(self.learning_rate) and self.learning_rate > 0,
            "weight_decay (a finite number, 0 or above)": math.isfinite(self.weight_decay) and self.weight_decay >= 0,
            "state_dropout (at least 0, below 1)": 0 <= self.state_dropout < 1,
            f"tie_break (one of {', '.join(BEST_ROUND_TIE_BREAKS)})": self.tie_break in BEST_ROUND_TIE_BREAKS,
            f"augment (one of {', '.join(AUGMENTATIONS)}, or several joined by '{COMBINE}')":
                is_augmentation(self.augment),
            f"image_norm (one of {', '.join(IMAGE_NORMS)})": self.image_norm in IMAGE_NORMS,
            f"gripper_input (one of {', '.join(GRIPPER_INPUTS)})": self.gripper_input in GRIPPER_INPUTS,
            f"image_pool (one of {', '.join(IMAGE_POOLS)})": self.image_pool in IMAGE_POOLS,
            "eval_mode": self.eval_mode in ("inprocess", "ros"),
            "strategy_args (a JSON object)": _is_json_object(self.strategy_args),
            f"attack (one of {NO_ATTACK}, {', '.join(ATTACKS)})": self.attack in (NO_ATTACK, *ATTACKS),
            "attackers (0 without an attack, 1..clients with one)":
                self.attackers == 0 if self.attack == NO_ATTACK else 1 <= self.attackers <= self.clients,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if self.attack in ATTACKS:
            try:
                Attack(self.attack, self.attack_scale)
            except ValueError as err:
                bad.append(f"attack_scale ({err})")
        elif self.attack_scale is not None:
            bad.append("attack_scale (given without an attack)")
        if bad:
            raise ValueError(f"preset '{self.name}': bad value for {', '.join(bad)}: {asdict(self)}")

    @property
    def train_envs(self) -> list[int]:
        return list(range(self.clients))

    @property
    def validation_env_ids(self) -> list[int]:
        return list(range(VALIDATION_START, VALIDATION_START + self.validation_envs))

    @property
    def test_env_ids(self) -> list[int]:
        return list(range(TEST_START, TEST_START + self.test_envs))

    @property
    def policy_args(self) -> dict:
        """The keyword arguments of flame_learning.policy.make_policy: the aggregator and every robot
        build the same policy from them."""
        return {"image_size": self.image_size, "image_norm": self.image_norm, "gripper_input": self.gripper_input,
                "image_pool": self.image_pool}

    @property
    def policy_call(self) -> str:
        return ", ".join(f"{key}={value!r}" for key, value in self.policy_args.items())

    @property
    def attack_spec(self) -> Attack | None:
        return None if self.attack == NO_ATTACK else Attack(self.attack, self.attack_scale)

    @property
    def attacker_envs(self) -> list[int]:
        """The robots (by env id) that attack: the last `attackers` ones, so a run's honest robots are
        the same whatever the attack."""
        return self.train_envs[len(self.train_envs) - self.attackers:]

    def with_overrides(self, **overrides) -> "Preset":
        """This preset with some fields changed. A strategy named here gets METHOD_ARGS for it, under
        the strategy_args given (which win key by key)."""
        given = {k: v for k, v in overrides.items() if v is not None}
        if "strategy" in given or "strategy_args" in given:
            strategy = given.get("strategy", self.strategy)
            own = given.get("strategy_args", self.strategy_args if "strategy" not in given else "{}")
            if _is_json_object(own):  # otherwise __post_init__ names it
                own = json.dumps({**METHOD_ARGS.get(strategy.lower(), {}), **json.loads(own)})
            given["strategy_args"] = own
        if "clients" in given and "clients_per_round" not in given:
            given["clients_per_round"] = min(self.clients_per_round, given["clients"]) \
                if self.clients_per_round < self.clients else given["clients"]
        return replace(self, **given)


def _is_json_object(text: str) -> bool:
    try:
        return isinstance(json.loads(text), dict)
    except json.JSONDecodeError:
        return False


PRESETS = {
    # CI: every stage runs once, on the smallest data that still has a validation split.
    "smoke": Preset(name="smoke", task="close_box", strategy="fedavg", clients=2, clients_per_round=2,
                    demos_per_client=2, eval_demos=1, rounds=2, local_epochs=1, batch_size=32, learning_rate=1e-3,
                    weight_decay=1e-5, image_size=64, validation_envs=1, test_envs=1, rollouts_per_env=1),
    # `./flame demo`: long enough to show learning on 2 CPU cores.
    "default": Preset(name="default", task="close_box", strategy="fedavg", clients=8, clients_per_round=8,
                      demos_per_client=10, eval_demos=2, rounds=8, local_epochs=5, batch_size=32,
                      learning_rate=1e-3, weight_decay=1e-5, image_size=64, validation_envs=5, test_envs=10,
                      rollouts_per_env=2),
    # Byzantine robots measured (docs/results/byzantine.md): 8 robots, all sampled every round, so a
    # robust strategy sees every attacker; run with --attack/--attacks and --attackers.
    "byzantine": Preset(name="byzantine", task="close_box", strategy="fedavg", clients=8, clients_per_round=8,
                        demos_per_client=5, eval_demos=2, rounds=5, local_epochs=2, batch_size=32,
                        learning_rate=1e-3, weight_decay=1e-5, image_size=64, validation_envs=3, test_envs=10,
                        rollouts_per_env=1),
    # The paper's fleet shape (400 robots, 20 per round) with little work per robot: fleet hosts of 100.
    "fleet": Preset(name="fleet", task="close_box", strategy="fedavg", clients=400, clients_per_round=20,
                    demos_per_client=2, eval_demos=1, rounds=5, local_epochs=2, batch_size=32, learning_rate=1e-3,
                    weight_decay=1e-5, image_size=64, validation_envs=2, test_envs=5, rollouts_per_env=1,
                    robots_per_host=100),
    # The paper's setup, for a machine with a GPU (the fleet preset's machinery).
    "paper": Preset(name="paper", task="close_box", strategy="fedavg", clients=400, clients_per_round=20,
                    demos_per_client=100, eval_demos=10, rounds=30, local_epochs=50, batch_size=32,
                    learning_rate=1e-4, weight_decay=0.0, image_size=128, validation_envs=10, test_envs=10,
                    rollouts_per_env=5, round_timeout=86400.0, robots_per_host=100),
}

# What a run of each preset costs, recording included (measured on the project's 2-core machines);
# the help of `flame demo` and the README's preset table say the same.
WALL_TIMES = {
    "smoke": "about a minute (CI)",
    "default": "12–20 minutes on 2 cores (as busy as the machine is)",
    "byzantine": "about 3 minutes on 2 cores",
    "fleet": "about 12 minutes on 2 cores (400 robots in 4 processes)",
    "paper": "days on 2 CPU cores: for a machine with a GPU",
}
