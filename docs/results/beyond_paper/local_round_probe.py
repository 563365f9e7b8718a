"""One federated round by hand, to see whether the robots' own training or the averaging stops the
policy from looking.

From a run's initial model (round_000.pt), robots 0..N-1 each train one round's local epochs on their
own demonstrations (the preset's batch size and augmentation), at the given learning rate, weight
decay and state dropout (default 0); after each robot, its policy and the plain average of those so far
are measured as in image_reliance.py on four demonstrations of robot 0, and each robot's policy on its
own held-out demonstrations (action RMSE, scaled).

    ./flame exec python docs/results/beyond_paper/local_round_probe.py RUN_DIR BAG_TASK_DIR LR WD [ROBOTS] [EPOCHS] [STATE_DROPOUT]
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import torch

from flame_learning.checkpoints import load_policy
from flame_learning.dataset import load_client_data, load_episodes, samples_from
from flame_learning.normalization import pixels
from flame_learning.training import TrainConfig, action_rmse, train

sys.path.insert(0, str(Path(__file__).parent))
from image_reliance import reliance  # noqa: E402

AUGMENT = "random_shift+colour_jitter"
DEMOS = 30


def average(models: list, like) -> torch.nn.Module:
    mean = copy.deepcopy(like)
    mean.load_state_dict({key: sum(m.state_dict()[key].float() for m in models) / len(models)
                          for key in like.state_dict()})
    return mean.eval()


def main(run_dir: str, task_dir: str, learning_rate: float, weight_decay: float, robots: int = 3,
         epochs: int = 5, state_dropout: float = 0.0) -> None:
    initial = load_policy(Path(run_dir) / "round_000.pt")
    size = initial.config.image_size
    probe = samples_from(load_episodes(Path(task_dir) / "env_0", 4), size)
    images, states = pixels(probe.images), probe.states
    config = dict(local_epochs=epochs, augment=AUGMENT, learning_rate=learning_rate, weight_decay=weight_decay,
                  state_dropout=state_dropout)
    print(f"learning rate {learning_rate:g}, weight decay {weight_decay:g}, {epochs} local epochs, "
          f"state dropout {state_dropout:g}\n")
    print("| policy | actions' change, images swapped | states swapped | keypoints' spread | held-out RMSE |")
    print("|---|---|---|---|---|")
    trained = []
    for robot in range(robots):
        model = copy.deepcopy(initial)
        data = load_client_data(Path(task_dir) / f"env_{robot}", size, demos=DEMOS)
        train(model, data.train, TrainConfig(seed=robot, **config))
        trained.append(model.eval())
        rows = [(f"robot {robot}", model, f"{action_rmse(model, data.validation):.4f}")]
        rows += [(f"average of robots 0–{robot}", average(trained, initial), "—")] if robot else []
        for name, policy, held_out in rows:
            by_image, by_state, spread = reliance(policy, images, states)
            shown = "—" if spread is None else f"{spread:.1e}"
            print(f"| {name} | {by_image:.4f} | {by_state:.4f} | {shown} | {held_out} |", flush=True)


if __name__ == "__main__":
    if len(sys.argv) not in (5, 6, 7, 8):
        raise SystemExit(__doc__)
    counts = [int(a) for a in sys.argv[5:7]]
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), *counts, *map(float, sys.argv[7:8]))
