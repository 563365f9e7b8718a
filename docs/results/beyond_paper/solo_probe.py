"""Can this policy read where the spatula lies at all? A policy trained without federation, long, on
one robot's demonstrations or on several robots' pooled (centralised), then grasp-probed in unseen scenes.

From a run's initial model (round_000.pt, so the same architecture and image size), the policy trains on
the training split of ROBOTS' demonstrations ("0", or "0-7" pooled; the preset's batch size and
augmentation) for EPOCHS epochs at the given learning rate, weight decay and state dropout, printing the
held-out action RMSE every 5 epochs (every epoch when pooled); it is saved beside the run as
solo_robots<ROBOTS>.pt. Then the first EPISODES evaluation scenes of the first robot's own environment
(same textures, lights and camera as its demonstrations, placements no demonstration shows) and, when
pooled, the first of each validation environment are driven by the policy and by the expert as in
grasp_probe.py.

Missing the handle in the robot's own environment says the encoder, the image size or the data is
short; reaching it there but not in the federated runs says federation or schedule is.

With --image-size N the policy is the initial model's architecture at N pixels, freshly initialised
(seed 0); the demonstrations are recorded at 128 px.

    ./flame exec python docs/results/beyond_paper/solo_probe.py RUN_DIR BAG_TASK_DIR ROBOTS EPOCHS LR WD STATE_DROPOUT \
        [--episodes 5] [--image-size N]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
import time
from pathlib import Path

import torch

from flame_learning.checkpoints import load_policy
from flame_learning.controller import PolicyController
from flame_learning.dataset import Samples, load_client_data
from flame_learning.policy import BCPolicy
from flame_learning.training import TrainConfig, action_rmse, train

sys.path.insert(0, str(Path(__file__).parent))
from grasp_probe import drive  # noqa: E402

AUGMENT = "random_shift+colour_jitter"
DEMOS = 30
REPORT_EVERY = 5
VALIDATION_ENVS = (400, 401, 402, 403, 404)


def pooled(parts: list[Samples]) -> Samples:
    return Samples(*(torch.cat([getattr(p, field) for p in parts]) for field in ("images", "states", "actions")))


def initial_policy(run_dir: Path, image_size: int) -> BCPolicy:
    initial = load_policy(run_dir / "round_000.pt")
    if not image_size or image_size == initial.config.image_size:
        return copy.deepcopy(initial)
    torch.manual_seed(0)
    return BCPolicy(dataclasses.replace(initial.config, image_size=image_size))


def trained_alone(run_dir: Path, task_dir: Path, robots: list[int], epochs: int, image_size: int,
                  **config) -> torch.nn.Module:
    model = initial_policy(run_dir, image_size)
    data = [load_client_data(task_dir / f"env_{robot}", model.config.image_size, demos=DEMOS) for robot in robots]
    train_set, held_out = pooled([d.train for d in data]), pooled([d.validation for d in data])
    print(f"robots {robots}: {len(train_set)} training frames, {len(held_out)} held out; {config}", flush=True)
    every = REPORT_EVERY if len(robots) == 1 else 1
    started = time.monotonic()
    for done in range(every, epochs + 1, every):
        train(model, train_set, TrainConfig(local_epochs=every, seed=done, augment=AUGMENT, **config))
        print(f"  epoch {done}: held-out RMSE {action_rmse(model, held_out):.4f} "
              f"({time.monotonic() - started:.0f} s)", flush=True)
    return model.eval()


def id_range(text: str) -> list[int]:
    """"3" -> [3], "0-7" -> [0, ..., 7] (robots or environments)."""
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def main(run_dir: str, task_dir: str, robots: str, epochs: int, learning_rate: float, weight_decay: float,
         state_dropout: float, episodes: int = 5, image_size: int = 0) -> None:
    chosen = id_range(robots)
    model = trained_alone(Path(run_dir), Path(task_dir), chosen, epochs, image_size, learning_rate=learning_rate,
                          weight_decay=weight_decay, state_dropout=state_dropout)
    saved = Path(run_dir) / f"solo_robots{robots}_{model.config.image_size}px.pt"
    torch.save(model.state_dict(), saved)
    print(f"saved {saved}\n")
    controller = PolicyController(model)
    scenes = [(chosen[0], e) for e in range(episodes)] + ([(v, 0) for v in VALIDATION_ENVS] if len(chosen) > 1 else [])
    print("| env | episode | driver | success | steps | first close | attached at | nearest to handle (cm) | "
          "cube height (cm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for env_id, episode in scenes:
        for driver, policy in (("policy", controller), ("expert", None)):
            row = drive(env_id, episode, policy)
            print(f"| {env_id} | {episode} | {driver} | " + " | ".join(str(v) for v in row.values()) + " |",
                  flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, kind in (("run_dir", str), ("task_dir", str), ("robots", str), ("epochs", int), ("learning_rate", float),
                       ("weight_decay", float), ("state_dropout", float)):
        parser.add_argument(name, type=kind)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--image-size", type=int, default=0)
    main(**vars(parser.parse_args()))
