"""One federated round by hand, to see whether the robots' own training or the averaging stops the
policy from looking.

From a run's initial model (round_000.pt), robots 0..N-1 each train one round's local epochs on their
own demonstrations (the probed runs' batch size and augmentation), at the given learning rate, weight
decay and state dropout; after each robot, its policy and the plain average of those so far are measured
as the image-reliance probe does on four demonstrations of robot 0 (--reliance-demos), and each robot's
policy on its own held-out demonstrations (action RMSE, scaled).

    ./flame probe local-round RUN_DIR BAG_TASK_DIR [--learning-rate 1e-3] [--weight-decay 1e-5]
        [--robots 3] [--epochs 5] [--state-dropout 0]
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import torch

from flame_learning.checkpoints import load_policy
from flame_learning.dataset import load_client_data, load_episodes, samples_from
from flame_learning.normalization import pixels
from flame_learning.training import TrainConfig, action_rmse, train

from .common import AUGMENT, add_training_arguments, reliance_cells, table_head, table_row


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="a run's folder, holding its initial model round_000.pt")
    parser.add_argument("task_dir", type=Path, help="one task's demonstrations, BAGS/TASK (env_0, env_1, …)")
    add_training_arguments(parser)
    parser.add_argument("--robots", type=int, default=3, help="robots 0..N-1 train (default %(default)s)")
    parser.add_argument("--epochs", type=int, default=5, help="local epochs of the round (default %(default)s)")
    parser.add_argument("--reliance-demos", type=int, default=4,
                        help="robot 0's demonstrations the image reliance is measured on (default %(default)s)")


def average(models: list, like) -> torch.nn.Module:
    mean = copy.deepcopy(like)
    mean.load_state_dict({key: sum(m.state_dict()[key].float() for m in models) / len(models)
                          for key in like.state_dict()})
    return mean.eval()


def run(args: argparse.Namespace) -> int:
    initial = load_policy(args.run_dir / "round_000.pt")
    size = initial.config.image_size
    views = initial.config.views
    probe = samples_from(load_episodes(args.task_dir / "env_0", args.reliance_demos), size, views=views)
    images, states = pixels(probe.images), probe.states
    config = dict(local_epochs=args.epochs, augment=AUGMENT, learning_rate=args.learning_rate,
                  weight_decay=args.weight_decay, state_dropout=args.state_dropout)
    print(f"learning rate {args.learning_rate:g}, weight decay {args.weight_decay:g}, {args.epochs} local epochs, "
          f"state dropout {args.state_dropout:g}\n")
    print(table_head("policy", "actions' change, images swapped", "states swapped", "keypoints' spread",
                     "held-out RMSE"))
    trained = []
    for robot in range(args.robots):
        model = copy.deepcopy(initial)
        data = load_client_data(args.task_dir / f"env_{robot}", size, demos=args.demos, views=views)
        train(model, data.train, TrainConfig(seed=robot, **config))
        trained.append(model.eval())
        rows = [(f"robot {robot}", model, f"{action_rmse(model, data.validation):.4f}")]
        rows += [(f"average of robots 0–{robot}", average(trained, initial), "—")] if robot else []
        for name, policy, held_out in rows:
            print(table_row(name, *reliance_cells(policy, images, states), held_out), flush=True)
    return 0
