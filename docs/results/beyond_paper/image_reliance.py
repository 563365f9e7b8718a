"""How much a run's policies look at the camera, round by round, on recorded demonstration frames.

For every round checkpoint of a run: the mean change of the actions (scaled, in [-1, 1]) when each
frame's image is swapped for another frame's (the state kept), and when its state is swapped (the
image kept). A policy that drives blind gives 0 for the image. For a spatial-softmax encoder, also the
keypoints' spread over the frames (std of each expected image coordinate, mean over the 256): near 0,
every feature map peaks in the same place whatever the scene.

    ./flame exec python docs/results/beyond_paper/image_reliance.py RUN_DIR BAG_ENV_DIR [DEMOS]
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from flame_learning.checkpoints import load_policy
from flame_learning.dataset import load_episodes, samples_from
from flame_learning.normalization import pixels
from flame_learning.policy import SpatialSoftmax


def reliance(model, images: torch.Tensor, states: torch.Tensor) -> tuple[float, float, float | None]:
    swap = torch.randperm(len(images), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        actions = model(images, states)
        by_image = (actions - model(images[swap], states)).abs().mean().item()
        by_state = (actions - model(images, states[swap])).abs().mean().item()
        pool = next((i for i, layer in enumerate(model.image_encoder) if isinstance(layer, SpatialSoftmax)), None)
        spread = None if pool is None else model.image_encoder[:pool + 1](images).std(0).mean().item()
    return by_image, by_state, spread


def main(run_dir: str, bag_dir: str, demos: int = 4) -> None:
    checkpoints = sorted(Path(run_dir).glob("round_*.pt"))
    if not checkpoints:
        raise SystemExit(f"{run_dir}: no round_*.pt checkpoints")
    episodes = load_episodes(Path(bag_dir), demos)
    print(f"{run_dir}: {len(checkpoints)} checkpoints, {demos} demonstrations of {bag_dir}\n")
    print("| round | actions' change, images swapped | actions' change, states swapped | keypoints' spread |")
    print("|---|---|---|---|")
    for path in checkpoints:
        model = load_policy(path)
        samples = samples_from(episodes, model.config.image_size)
        by_image, by_state, spread = reliance(model, pixels(samples.images), samples.states)
        shown = "—" if spread is None else f"{spread:.1e}"
        print(f"| {int(path.stem.split('_')[1])} | {by_image:.4f} | {by_state:.4f} | {shown} |", flush=True)


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2], *(int(a) for a in sys.argv[3:]))
