"""How much a run's policies look at the camera, round by round, on recorded demonstration frames.

For every round checkpoint of a run: the mean change of the actions (scaled, in [-1, 1]) when each
frame's image is swapped for another frame's (the state kept), and when its state is swapped (the
image kept). A policy that drives blind gives 0 for the image. For a spatial-softmax encoder, also the
keypoints' spread over the frames (std of each expected image coordinate, mean over the 256): near 0,
every feature map peaks in the same place whatever the scene.

    ./flame probe image-reliance RUN_DIR BAG_ENV_DIR [--demos 4]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flame_learning.checkpoints import load_policy
from flame_learning.dataset import load_episodes, samples_from
from flame_learning.normalization import pixels

from .common import reliance_cells, table_head, table_row


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="a run's folder, holding its round_*.pt")
    parser.add_argument("bag_dir", type=Path, help="one environment's demonstrations, e.g. BAGS/TASK/env_0")
    parser.add_argument("--demos", type=int, default=4, help="demonstrations measured on (default %(default)s)")


def run(args: argparse.Namespace) -> int:
    checkpoints = sorted(args.run_dir.glob("round_*.pt"))
    if not checkpoints:
        raise SystemExit(f"flame probe image-reliance: {args.run_dir}: no round_*.pt checkpoints")
    episodes = load_episodes(args.bag_dir, args.demos)
    print(f"{args.run_dir}: {len(checkpoints)} checkpoints, {args.demos} demonstrations of {args.bag_dir}\n")
    print(table_head("round", "actions' change, images swapped", "actions' change, states swapped",
                     "keypoints' spread"))
    for path in checkpoints:
        model = load_policy(path)
        samples = samples_from(episodes, model.config.image_size, views=model.config.views)
        print(table_row(int(path.stem.split("_")[1]), *reliance_cells(model, pixels(samples.images), samples.states)),
              flush=True)
    return 0
