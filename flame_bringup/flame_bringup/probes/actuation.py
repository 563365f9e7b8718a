"""Does ELSA's actuation cost a run its test success? Its best round rolled out on the test environments with
the velocity clamp and the gripper threshold each as ELSA has them or not.

ELSA clamps the policy's joint velocities to ±1 rad/s and opens the gripper where (p + 1)/2 > 0.5, i.e. p > 0,
for an output p trained on gripper_open labels of 0 and 1: a gripper the expert keeps closed (label 0) is
predicted right on that threshold. Our experts move some joints faster than 1 rad/s. The variants:
`elsa` (both, as the run was evaluated), `no-clamp`, `midpoint` (open where p > 0.5, the labels' midpoint),
`no-clamp+midpoint`. For runs trained on ELSA's labels (`--labels elsa`); the same episodes for each variant.

    ./flame probe actuation RUN_DIR [--episodes 5] [--variants elsa midpoint]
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

VARIANTS = ("elsa", "no-clamp", "midpoint", "no-clamp+midpoint")


def actuation(variant: str):
    """(action, labels) -> (joint velocities, gripper command) under `variant` (ELSA's labels)."""
    clamp = np.inf if "no-clamp" in variant else ELSA_VELOCITY_CLAMP
    threshold = 0.5 if "midpoint" in variant else 0.0  # ELSA: (p + 1)/2 > 0.5

    def to_command(action, _labels="elsa"):
        action = np.asarray(action, dtype=np.float64)
        return np.clip(action[:7], -clamp, clamp), 1.0 if action[7] > threshold else 0.0
    return to_command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="a finished run's folder (evaluation.json, round_*.pt)")
    parser.add_argument("--episodes", type=int, default=5, help="per test environment (default %(default)s)")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)  # one episode at a time: more threads only spin
    evaluation, config = finished_run(args.run_dir, "actuation")
    best, task, envs = evaluation["best_round"], config.task, config.test_envs
    try:
        model = load_policy(model_path(args.run_dir, best))
    except CheckpointError as err:
        raise SystemExit(f"flame probe actuation: {err}") from None
    if model.config.labels != "elsa":
        raise SystemExit(f"flame probe actuation: {args.run_dir} was trained on '{model.config.labels}' labels; "
                         "the probe varies ELSA's actuation (--labels elsa)")
    print(f"{args.run_dir}: {task}, round {best}, {len(envs)} test environments × {args.episodes} episode(s)\n")
    print(table_head("actuation", "velocity clamp", "gripper opens where", "successes", "wall"))
    robot = SimRobot(task, config.index_seed, config.camera_size or model.config.image_size, views=model.config.views)
    for variant in args.variants:
        started = time.perf_counter()
        wins = successes_on_test(robot, PolicyController(model, actuation(variant)), config, args.episodes)
        clamp = "none" if "no-clamp" in variant else f"±{ELSA_VELOCITY_CLAMP:g} rad/s"
        print(table_row(variant, clamp, "p > 0.5" if "midpoint" in variant else "p > 0 (ELSA)",
                        f"{wins}/{len(envs) * args.episodes}", f"{time.perf_counter() - started:.0f} s"), flush=True)
    robot.close()
    return 0
