"""The environment index: env id -> task, variation factors and seed (docs/ARCHITECTURE.md, "Environments").

Re-instantiating an env id gives the same scene bit for bit; FLAME's split per task is
0-399 train (one per client), 400-409 validation, 410-419 test.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .factors import Factors, sample_factors
from .tasks import make_task

FLAME_ENVS_PER_TASK = 420
HELD_OUT = 10  # validation and test environments each, in FLAME's 420


@dataclass(frozen=True)
class EnvSpec:
    env_id: int
    task: str
    seed: int
    split: str
    factors: Factors

    def to_json(self) -> dict:
        return {"env_id": self.env_id, "task": self.task, "seed": self.seed, "split": self.split,
                "factors": self.factors.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> EnvSpec:
        return cls(env_id=int(data["env_id"]), task=data["task"], seed=int(data["seed"]), split=data["split"],
                   factors=Factors.from_json(data["factors"]))


def split_of(env_id: int, count: int) -> str:
    held_out = round(HELD_OUT * count / FLAME_ENVS_PER_TASK) if count >= 42 else 0
    if env_id >= count - held_out:
        return "test"
    if env_id >= count - 2 * held_out:
        return "validation"
    return "train"


def _hashed_seed(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")


def _env_seed(task: str, index_seed: int, env_id: int) -> int:
    return _hashed_seed(f"{task}/{index_seed}/{env_id}")


def demo_seed(env_seed: int, attempt: int) -> int:
    """The scene seed of an environment's demonstration attempt (the recorder's episodes)."""
    return _hashed_seed(f"demo/{env_seed}/{attempt}")


def rollout_seed(env_seed: int, episode: int, run_seed: int = 0) -> int:
    """The scene seed of an environment's evaluation rollout; another run seed draws other rollouts
    of the same environment (0: FLAME-ROS's fixed ones)."""
    run = "" if run_seed == 0 else f"{run_seed}/"
    return _hashed_seed(f"rollout/{env_seed}/{run}{episode}")


def scene_seed(env_seed: int, scene: int) -> int:
    """The seed of an environment's extra scene, rendered and labelled for training its perception
    (flame_learning.objects): never a demonstration's or a rollout's placement."""
    return _hashed_seed(f"scene/{env_seed}/{scene}")


def make_env(task: str, env_id: int, index_seed: int = 0, count: int = FLAME_ENVS_PER_TASK) -> EnvSpec:
    if env_id < 0:
        raise ValueError(f"env id must be non-negative, got {env_id}")
    task_obj = make_task(task)
    seed = _env_seed(task, index_seed, env_id)
    factors = sample_factors(np.random.default_rng(seed), task_obj.scale_range)
    return EnvSpec(env_id=env_id, task=task, seed=seed, split=split_of(env_id, count), factors=factors)


def make_index(task: str, count: int, seed: int = 0) -> dict:
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    return {"task": task, "count": count, "seed": seed,
            "environments": [make_env(task, i, seed, count).to_json() for i in range(count)]}


def load_index(path: Path) -> dict[int, EnvSpec]:
    try:
        data = json.loads(Path(path).read_text())
        return {int(e["env_id"]): EnvSpec.from_json(e) for e in data["environments"]}
    except FileNotFoundError:
        raise ValueError(f"environment index {path} does not exist (make one with ./flame envs)") from None
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"environment index {path} is malformed: {err}") from None
