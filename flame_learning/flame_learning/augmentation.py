"""Image augmentation in local training: beyond the paper, which trains on the frames as recorded.

`random_shift` is DrQ's (Kostrikov et al., 2020) and the first thing a robot-learning engineer
tries when a policy with a small image encoder overfits a few demonstrations: each frame is padded
by replicating its border and cropped back at a random offset, so the policy cannot key on exact
pixel positions. Only training sees it; evaluation and rollouts see the frames as they are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

NO_AUGMENTATION = "none"
RANDOM_SHIFT = "random_shift"
AUGMENTATIONS = (NO_AUGMENTATION, RANDOM_SHIFT)

# DrQ pads 84-pixel frames by 4: about 5 % of the side.
SHIFT_FRACTION = 4 / 84


def check_augmentation(name: str) -> str:
    if name not in AUGMENTATIONS:
        raise ValueError(f"unknown augmentation '{name}'; known: {', '.join(AUGMENTATIONS)}")
    return name


def random_shift(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """(B, C, H, W) float images, each shifted by up to ±pad pixels in x and y (border replicated)."""
    batch, _channels, height, width = images.shape
    pad = max(1, round(SHIFT_FRACTION * max(height, width)))
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (batch, 2), generator=generator)
    rows = torch.arange(height).view(1, height, 1) + offsets[:, 0].view(batch, 1, 1)
    cols = torch.arange(width).view(1, 1, width) + offsets[:, 1].view(batch, 1, 1)
    index = torch.arange(batch).view(batch, 1, 1)
    return padded.permute(0, 2, 3, 1)[index, rows, cols].permute(0, 3, 1, 2).contiguous()


def augment(images: torch.Tensor, name: str, generator: torch.Generator) -> torch.Tensor:
    """A training batch of policy images under augmentation `name` ("none": unchanged)."""
    return random_shift(images, generator) if name == RANDOM_SHIFT else images
