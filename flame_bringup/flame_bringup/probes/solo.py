"""Can this policy read where the spatula lies at all? A policy trained without federation, long, on
one robot's demonstrations or on several robots' pooled (centralised), then grasp-probed in unseen scenes.

From a run's initial model (round_000.pt, so the same architecture and image size), the policy trains on
the training split of ROBOTS' demonstrations ("0", or "0-7" pooled; the probed runs' batch size and
augmentation) for EPOCHS epochs at the given learning rate, weight decay and state dropout, printing the
held-out action RMSE every 5 epochs (every epoch when pooled); it is saved beside the run as
solo_robots<ROBOTS>_<SIZE>px.pt. Then the first EPISODES evaluation scenes of the first robot's own
environment (same textures, lights and camera as its demonstrations, placements no demonstration shows)
and, when pooled, the first of each validation environment are driven by the policy and by the expert as
the grasp probe does.

Missing the handle in the robot's own environment says the encoder, the image size or the data is
short; reaching it there but not in the federated runs says federation or schedule is.

With --image-size N the policy is the initial model's architecture at N pixels, freshly initialised
(seed 0); the demonstrations are recorded at 128 px.

    ./flame probe solo RUN_DIR BAG_TASK_DIR --robots 0 --epochs 40 [--learning-rate 1e-3] [--weight-decay 1e-5]
        [--state-dropout 0.5] [--episodes 5] [--image-size N]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from pathlib import Path

import torch

from flame_learning.checkpoints import load_policy
from flame_learning.controller import PolicyController
from flame_learning.dataset import Samples, load_client_data
from flame_learning.policy import BCPolicy
from flame_learning.training import TrainConfig, action_rmse, train

from .common import (
    AUGMENT,
    GRASP_COLUMNS,
    VALIDATION_ENVS,
    add_training_arguments,
    grasp_episode,
    id_range,
    range_label,
    table_head,
    table_row,
)

REPORT_EVERY = 5  # epochs between held-out RMSEs of one robot's policy (pooled: every epoch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="a run's folder, holding its initial model round_000.pt")
    parser.add_argument("task_dir", type=Path, help="scoop_with_spatula's demonstrations, BAGS/scoop_with_spatula")
    parser.add_argument("--robots", type=id_range, default=[0],
                        help="whose demonstrations: one robot, or a range pooled, e.g. 0-7 (default 0)")
    parser.add_argument("--epochs", type=int, default=40, help="training epochs (default %(default)s)")
    add_training_arguments(parser)
    parser.add_argument("--episodes", type=int, default=5,
                        help="evaluation scenes of the first robot's environment grasp-probed (default %(default)s)")
    parser.add_argument("--image-size", type=int, default=0,
                        help="the policy's image size in pixels (default: the initial model's)")


def pooled(parts: list[Samples]) -> Samples:
    return Samples(*(torch.cat([getattr(p, field) for p in parts]) for field in ("images", "states", "actions")))


def initial_policy(run_dir: Path, image_size: int) -> BCPolicy:
    initial = load_policy(run_dir / "round_000.pt")
    if not image_size or image_size == initial.config.image_size:
        return copy.deepcopy(initial)
    torch.manual_seed(0)
    return BCPolicy(dataclasses.replace(initial.config, image_size=image_size))


def trained_alone(args: argparse.Namespace, robots: list[int]) -> torch.nn.Module:
    model = initial_policy(args.run_dir, args.image_size)
    data = [load_client_data(args.task_dir / f"env_{robot}", model.config.image_size, demos=args.demos,
                              views=model.config.views)
            for robot in robots]
    train_set, held_out = pooled([d.train for d in data]), pooled([d.validation for d in data])
    config = dict(learning_rate=args.learning_rate, weight_decay=args.weight_decay, state_dropout=args.state_dropout)
    print(f"robots {robots}: {len(train_set)} training frames, {len(held_out)} held out; {config}", flush=True)
    every = REPORT_EVERY if len(robots) == 1 else 1
    started, done = time.monotonic(), 0
    while done < args.epochs:
        chunk = min(every, args.epochs - done)  # the last one shorter, when EPOCHS is not a multiple
        done += chunk
        train(model, train_set, TrainConfig(local_epochs=chunk, seed=done, augment=AUGMENT, **config))
        print(f"  epoch {done}: held-out RMSE {action_rmse(model, held_out):.4f} "
              f"({time.monotonic() - started:.0f} s)", flush=True)
    return model.eval()


def run(args: argparse.Namespace) -> int:
    chosen = args.robots
    model = trained_alone(args, chosen)
    saved = args.run_dir / f"solo_robots{range_label(chosen)}_{model.config.image_size}px.pt"
    torch.save(model.state_dict(), saved)
    print(f"saved {saved}\n")
    controller = PolicyController(model)
    scenes = [(chosen[0], e) for e in range(args.episodes)]
    scenes += [(v, 0) for v in VALIDATION_ENVS] if len(chosen) > 1 else []
    print(table_head("env", "episode", "driver", *GRASP_COLUMNS))
    for env_id, episode in scenes:
        for driver, policy in (("policy", controller), ("expert", None)):
            print(table_row(env_id, episode, driver, *grasp_episode(env_id, episode, policy)), flush=True)
    return 0
