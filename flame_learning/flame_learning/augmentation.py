"""Image augmentation in local training: beyond the paper, which trains on the frames as recorded.

`random_shift` is DrQ's (Kostrikov et al., 2020) and the first thing a robot-learning engineer
tries when a policy with a small image encoder overfits a few demonstrations: each frame is padded
by replicating its border and cropped back at a random offset, so the policy cannot key on exact
pixel positions. `colour_jitter` answers the other half of FLAME's variation factors: every
environment has its own object and table colours and light colour, and the held-out environments'
are unseen, so each training frame's brightness, contrast and per-channel gains are redrawn.
Names join with `+` and apply left to right (`random_shift+colour_jitter`). Only training sees
them; evaluation and rollouts see the frames as they are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

NO_AUGMENTATION = "none"
RANDOM_SHIFT = "random_shift"
COLOUR_JITTER = "colour_jitter"
AUGMENTATIONS = (NO_AUGMENTATION, RANDOM_SHIFT, COLOUR_JITTER)
COMBINE = "+"

# DrQ pads 84-pixel frames by 4: about 5 % of the side.
SHIFT_FRACTION = 4 / 84
# Drawn per frame, on intensities in [0, 1]: brightness added, contrast about the frame's mean, and a
# gain per channel (a light's colour tints the whole frame). Moderate ranges, chosen once and not tuned:
# the frames stay recognisable while no training environment's colours are the only ones seen.
BRIGHTNESS = 0.2
CONTRAST = 0.4
CHANNEL_GAIN = 0.4


def _parts(name: str) -> list[str]:
    return [] if name == NO_AUGMENTATION else name.split(COMBINE)


def check_augmentation(name: str) -> str:
    """`name` if it is "none", one augmentation or several joined by "+" (each once); else ValueError."""
    parts = _parts(name) if isinstance(name, str) else [name]
    known = [a for a in AUGMENTATIONS if a != NO_AUGMENTATION]
    if any(part not in known for part in parts) or len(set(parts)) != len(parts):
        raise ValueError(f"unknown augmentation {name!r}; known: {', '.join(AUGMENTATIONS)}, or several of "
                         f"{', '.join(known)} joined by '{COMBINE}' (each once)")
    return name


def is_augmentation(name: str) -> bool:
    try:
        check_augmentation(name)
    except ValueError:
        return False
    return True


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


def colour_jitter(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """(B, C, H, W) policy images in [-1, 1], each with its own brightness, contrast and channel gains."""
    batch, channels = images.shape[:2]
    uniform = lambda *shape: 2.0 * torch.rand(*shape, generator=generator) - 1.0  # noqa: E731 (in [-1, 1))
    intensity = (images + 1.0) / 2.0
    mean = intensity.mean(dim=(1, 2, 3), keepdim=True)
    contrast = 1.0 + CONTRAST * uniform(batch, 1, 1, 1)
    gain = 1.0 + CHANNEL_GAIN * uniform(batch, channels, 1, 1)
    brightness = BRIGHTNESS * uniform(batch, 1, 1, 1)
    jittered = (((intensity - mean) * contrast + mean) * gain + brightness).clamp(0.0, 1.0)
    return jittered * 2.0 - 1.0


_AUGMENT = {RANDOM_SHIFT: random_shift, COLOUR_JITTER: colour_jitter}


def augment(images: torch.Tensor, name: str, generator: torch.Generator) -> torch.Tensor:
    """A training batch of policy images under augmentation `name` ("none": unchanged)."""
    for part in _parts(name):
        images = _AUGMENT[part](images, generator)
    return images
