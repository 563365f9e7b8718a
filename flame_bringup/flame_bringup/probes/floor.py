"""What success does a policy that knows nothing get? A run's test episodes rolled out by its initial model
(round 0, untrained) and by constant actions: every joint at ±1 rad/s (ELSA's velocity clamp), the signs drawn
at random and held for the whole episode, the gripper open. The floor under a task's success rate: a sweep of
the arm closes an open box now and then, and a figure near it is not learning.

    ./flame probe floor RUN_DIR [--episodes 5] [--constants 8] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from flame_learning.checkpoints import CheckpointError, load_policy, model_path
from flame_learning.controller import PolicyController
from flame_learning.normalization import ELSA_VELOCITY_CLAMP
from flame_learning.rollout import SimRobot

from .common import finished_run, successes_on_test, table_head, table_row

ARM_JOINTS = 7
GRIPPER_OPEN = 1.0


class ConstantAction:
    """A controller that sends the same joint velocities at every step, whatever it sees."""

    def __init__(self, velocities: np.ndarray):
        self.velocities = np.asarray(velocities, dtype=np.float64)

    def reset(self) -> None:
        pass

    def act(self, _image: np.ndarray, _arm_positions: np.ndarray) -> tuple[np.ndarray, float]:
        return self.velocities.copy(), GRIPPER_OPEN


def constant_actions(count: int, seed: int) -> list[np.ndarray]:
    """`count` joint velocity vectors of ±ELSA_VELOCITY_CLAMP, signs drawn from `seed`, no two alike."""
    if not 0 < count <= 2 ** ARM_JOINTS:
        raise ValueError(f"--constants {count}: want 1 to {2 ** ARM_JOINTS} (the sign patterns of {ARM_JOINTS} "
                         "joints)")
    rng = np.random.default_rng(seed)
    patterns = rng.choice(2 ** ARM_JOINTS, size=count, replace=False)
    return [ELSA_VELOCITY_CLAMP * np.array([1.0 if p >> j & 1 else -1.0 for j in range(ARM_JOINTS)])
            for p in patterns]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="a finished run's folder (run.json, evaluation.json, round_000.pt)")
    parser.add_argument("--episodes", type=int, default=5, help="per test environment (default %(default)s)")
    parser.add_argument("--constants", type=int, default=8, help="constant actions to try (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="draws the constant actions' signs")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)  # one episode at a time: more threads only spin
    evaluation, config = finished_run(args.run_dir, "floor")
    try:
        constants = constant_actions(args.constants, args.seed)
        initial = load_policy(model_path(args.run_dir, 0))
    except (ValueError, CheckpointError) as err:
        raise SystemExit(f"flame probe floor: {err}") from None
    task, envs = config.task, config.test_envs
    print(f"{args.run_dir}: {task}, {len(envs)} test environments × {args.episodes} episode(s), at most "
          f"{config.max_steps} steps; the run's best round was {evaluation.get('best_round')}\n")
    print(table_head("policy", "joint velocities (rad/s)", "successes", "wall"))
    robot = SimRobot(task, config.index_seed, config.camera_size or initial.config.image_size,
                     views=initial.config.views)
    controllers = [("initial model (round 0)", "its own", PolicyController(initial))]
    controllers += [(f"constant {k}", " ".join(f"{v:+g}" for v in velocities), ConstantAction(velocities))
                    for k, velocities in enumerate(constants, 1)]
    for name, velocities, controller in controllers:
        started = time.perf_counter()
        wins = successes_on_test(robot, controller, config, args.episodes)
        print(table_row(name, velocities, f"{wins}/{len(envs) * args.episodes}",
                        f"{time.perf_counter() - started:.0f} s"), flush=True)
    robot.close()
    return 0
