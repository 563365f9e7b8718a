"""How many scenes does the policy's image encoder need to find the objects a grasp needs? A regression probe.

In one environment (fixed textures, lights and camera), or spread evenly over several, scenes are drawn as
the recorder draws them (demonstration seeds) and the first front-camera frame of each is rendered. The
policy's image encoder (the architecture of a run's initial model, freshly initialised; with --image-size,
at that size) with a linear head learns to tell where the task's two objects lie on the table (x, y in
metres, world frame; scoop_with_spatula: the handle's and the blade's centres, insert_onto_square_peg: the
ring's and the target peg's) from that frame alone, on N scenes for each N asked, with the run's
augmentation. Held-out scenes (evaluation seeds, which no demonstration shows) of the test environment (by
default the first training one; another one has looks and a camera pose no training scene shows) measure
the error in cm. A scoop grasp needs about a centimetre; the federated runs hold 30 scenes per robot, 240
in all.

    ./flame probe localisation RUN_DIR [--task T] [--envs 0 | 0-7] [--test-env E]
        [--scenes 30 240 2000] [--held-out 200] [--epochs 60] [--image-size N]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flame_learning.augmentation import augment
from flame_learning.checkpoints import load_policy
from flame_learning.normalization import pixels, prepare_images
from flame_learning.policy import BCPolicy
from flame_sim.envs import demo_seed, make_env, rollout_seed
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

from .common import AUGMENT, SCOOP, id_range, in_turn, range_label, table_head, table_row

# The tasks whose grasp has to find an object precisely; what it has to find is the task's key objects
# (`Task.key_objects`), located here on the table (x, y).
TASKS_LOCATED = (SCOOP, "insert_onto_square_peg")
BATCH = 32


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="a run's folder; its round_000.pt gives the encoder's architecture")
    parser.add_argument("--task", choices=sorted(TASKS_LOCATED), default=SCOOP, help="default %(default)s")
    parser.add_argument("--envs", type=id_range, default=[0],
                        help="training environments: one id or a range, e.g. 0-7 (default 0)")
    parser.add_argument("--test-env", type=int, default=None,
                        help="the environment of the held-out scenes (default: the first training one)")
    parser.add_argument("--scenes", type=int, nargs="+", default=[30, 240, 2000], dest="scene_counts",
                        help="training scenes, one locator trained for each count (default %(default)s)")
    parser.add_argument("--held-out", type=int, default=200, help="held-out scenes (default %(default)s)")
    parser.add_argument("--epochs", type=int, default=60,
                        help="updates per training scene, in epochs' worth (default %(default)s)")
    parser.add_argument("--image-size", type=int, default=0,
                        help="the encoder's image size in pixels (default: the initial model's)")


def scenes(task: str, env_id: int, seeds: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """First frames (N, 128, 128, 3) and where the task's key objects lie on the table, (N, 4) metres."""
    spec = make_env(task, env_id)
    sim = FlameSim(make_task(task), spec.factors)
    frames, where = [], []
    try:
        for seed in seeds:
            sim.reset(seed)
            frames.append(sim.render())
            where.append(np.concatenate([position[:2] for position in sim.task.key_objects(sim).values()]))
    finally:
        sim.close()
    return np.stack(frames), np.stack(where).astype(np.float32)


def key_object_names(task: str) -> list[str]:
    sim = FlameSim(make_task(task), make_env(task, 0).factors)
    try:
        sim.reset_scene(0)
        return list(sim.task.key_objects(sim))
    finally:
        sim.close()


class Locator(nn.Module):
    """The encoder and a linear head, which answers in units of the training scenes' spread about their
    mean place (so every target starts equally easy to learn)."""

    def __init__(self, config, mean: torch.Tensor, scale: torch.Tensor):
        super().__init__()
        self.encoder = BCPolicy(config).image_encoder
        self.head = nn.Linear(256, len(mean))
        self.register_buffer("mean", mean)
        self.register_buffer("scale", scale)

    def forward(self, image):
        return self.mean + self.scale * self.head(self.encoder(image))


class MeanPlace(nn.Module):
    """The guess without an image: the training scenes' mean place."""

    def __init__(self, value: torch.Tensor):
        super().__init__()
        self.value = value

    def forward(self, image):
        return self.value.expand(len(image), -1)


def fit(config, images: torch.Tensor, where: torch.Tensor, epochs: int, seed: int) -> Locator:
    torch.manual_seed(seed)
    model = Locator(config, where.mean(0), where.std(0) + 1e-3)
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-5)
    generator = torch.Generator().manual_seed(seed)
    steps = max(1, epochs * len(images) // BATCH)  # the same number of updates per scene for every N
    model.train()
    for _ in range(steps):
        batch = torch.randint(len(images), (min(BATCH, len(images)),), generator=generator)
        shown = augment(pixels(images[batch]), AUGMENT, generator)
        loss = nn.functional.mse_loss(model(shown), where[batch])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model.eval()


def error_cm(model: nn.Module, images: torch.Tensor, where: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        guess = model(pixels(images))
    return 100 * (guess - where).reshape(len(where), -1, 2).norm(dim=2).numpy()  # (N, targets)


def spread_over(task: str, envs: list[int], count: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` demonstration scenes, taken from the environments in turn (the first N of them spread
    evenly for every N)."""
    order = in_turn(len(envs), count)
    each = max(k for k, _ in order) + 1
    per_env = [scenes(task, env, [demo_seed(make_env(task, env).seed, k) for k in range(each)]) for env in envs]
    return (np.stack([per_env[i][0][k] for k, i in order]), np.stack([per_env[i][1][k] for k, i in order]))


def error_row(label, miss: np.ndarray) -> str:
    """Median and 90th percentile of each target's error."""
    return table_row(label, *(f"{statistic(miss[:, target]):.1f}" for target in range(miss.shape[1])
                              for statistic in (np.median, lambda e: np.percentile(e, 90))))


def run(args: argparse.Namespace) -> int:
    task, train_envs = args.task, args.envs
    config = load_policy(args.run_dir / "round_000.pt").config
    config = dataclasses.replace(config, image_size=args.image_size or config.image_size)
    test_env = train_envs[0] if args.test_env is None else args.test_env
    started = time.monotonic()
    train_frames, train_where = spread_over(task, train_envs, max(args.scene_counts))
    test_frames, test_where = scenes(task, test_env, [rollout_seed(make_env(task, test_env).seed, k)
                                                      for k in range(args.held_out)])
    print(f"{task}: trained on envs {range_label(train_envs)}, tested on env {test_env}, {config.image_size} px: "
          f"rendered {len(train_frames)} + {args.held_out} scenes in {time.monotonic() - started:.0f} s", flush=True)
    images = prepare_images(train_frames, config.image_size)
    test_images = prepare_images(test_frames, config.image_size)
    where, test = torch.from_numpy(train_where), torch.from_numpy(test_where)
    names = key_object_names(task)
    print("\n" + table_head("training scenes", f"{names[0]}: median error (cm)", "90th percentile",
                            f"{names[1]}: median", "90th percentile"))
    print(error_row("0 (guess the mean place)", error_cm(MeanPlace(where.mean(0)), test_images, test)), flush=True)
    for count in args.scene_counts:
        model = fit(config, images[:count], where[:count], args.epochs, seed=count)
        print(error_row(count, error_cm(model, test_images, test)), flush=True)
    print(f"\n({time.monotonic() - started:.0f} s)")
    return 0
