"""Where a scoop_with_spatula policy closes the gripper, against the expert in the same episodes.

For each environment, the first episode of the online evaluation (same seed): the step at which the
gripper is first commanded closed, whether the spatula got attached (both fingers on it while closed),
how close the hand's centre came to the handle, and how high the cube went. The expert's row is the
same episode driven by the expert that recorded the demonstrations.

    ./flame probe grasp RUN_DIR/round_008.pt --envs 400 401 402 403 404
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flame_learning.checkpoints import load_policy
from flame_learning.controller import PolicyController

from .common import GRASP_COLUMNS, VALIDATION_ENVS, grasp_episode, table_head, table_row


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="the policy, a run's round_NNN.pt")
    parser.add_argument("--envs", type=int, nargs="+", default=list(VALIDATION_ENVS),
                        help="scoop_with_spatula environments, an episode each (default: the validation ones, "
                             "%(default)s)")


def run(args: argparse.Namespace) -> int:
    controller = PolicyController(load_policy(args.checkpoint))
    print(table_head("env", "driver", *GRASP_COLUMNS))
    for env_id in args.envs:
        for driver, chosen in (("policy", controller), ("expert", None)):
            print(table_row(env_id, driver, *grasp_episode(env_id, 0, chosen)), flush=True)
    return 0
