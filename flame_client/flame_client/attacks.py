"""Byzantine robots: the built-in attacks and what each does to a robot's train reply
(docs/ARCHITECTURE.md, "Byzantine robots"). The ClientApp that carries them out is
`flame_client.apps.byzantine`; this module holds only their names, scales and arithmetic, so
presets and the command line can check an attack without importing torch or Flower.

A Byzantine robot keeps to the federation contract: it registers, answers every instruction in
time with the global model's array names, dtypes and shapes, finite values and the `num-examples`
it declared, so every check of the aggregator passes. Only the weights it sends are poisoned. With
g the global model it received and l the model it trained from g on its own demonstrations:

  sign_flip      trains honestly, then returns g − s·(l − g): its honest update reversed and
                 stretched s times (default s = 4: were all updates alike, FedAvg over 6 honest and
                 2 such robots would move the model by (6 − 2·4)/8 = −1/4 of an honest update,
                 away from the demonstrations, every round).
  noise          trains honestly, then returns g + N(0, (s·σ_t)²) for every tensor t, where σ_t is
                 the standard deviation over t's entries of the robot's honest update l_t − g_t
                 (default s = 10): noise s times the size of a real update, whatever the learning
                 rate; seeded by the robot's seed and the round.
  free_rider     returns g unchanged without training, claiming its training samples as
                 `num-examples` and the global model's loss on them as `train_loss`.
  label_shuffle  data poisoning: trains on its own demonstrations with the actions permuted across
                 samples (each image and state paired with another step's action), with the honest
                 training code; its update is a real one of the wrong mapping.

Evaluation stays honest for all four.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

NO_ATTACK = "none"
# attack -> its default scale, or None for an attack that takes none
DEFAULT_SCALES: dict[str, float | None] = {"sign_flip": 4.0, "noise": 10.0, "free_rider": None,
                                           "label_shuffle": None}
ATTACKS = tuple(DEFAULT_SCALES)
SCALED_ATTACKS = tuple(name for name, scale in DEFAULT_SCALES.items() if scale is not None)


@dataclass(frozen=True)
class Attack:
    """One attack as a robot carries it out; `scale` None means the attack's default."""

    name: str
    scale: float | None = None

    def __post_init__(self):
        if self.name not in DEFAULT_SCALES:
            raise ValueError(f"unknown attack '{self.name}'; the attacks are {', '.join(ATTACKS)}")
        default = DEFAULT_SCALES[self.name]
        if default is None:
            if self.scale is not None:
                raise ValueError(f"attack '{self.name}' takes no scale (only {' and '.join(SCALED_ATTACKS)} do), "
                                 f"got attack-scale {self.scale}")
            return
        scale = default if self.scale is None else self.scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale < 0:
            raise ValueError(f"attack '{self.name}': the scale must be a finite number >= 0, got {self.scale!r}")
        object.__setattr__(self, "scale", float(scale))

    @classmethod
    def from_node_config(cls, config: Mapping) -> Attack:
        """From a robot's node config: `attack` (required) and `attack-scale` (optional)."""
        if "attack" not in config:
            raise ValueError(f"node_config has no 'attack' (one of {', '.join(ATTACKS)})")
        return cls(str(config["attack"]), config.get("attack-scale"))

    def node_config(self) -> str:
        """The node-config entries (Flower's key=value syntax) that make a robot carry this attack out."""
        return f"attack='{self.name}'" + ("" if self.scale is None else f" attack-scale={self.scale!r}")

    def describe(self) -> str:
        return self.name if self.scale is None else f"{self.name} (scale {self.scale:g})"


def sign_flipped(global_arrays: list[np.ndarray], local_arrays: list[np.ndarray], scale: float) -> list[np.ndarray]:
    """g − scale·(l − g) per tensor, in the global model's dtypes."""
    return [(g - scale * (loc.astype(np.float64) - g)).astype(g.dtype) for g, loc in zip(global_arrays, local_arrays)]


def noised(global_arrays: list[np.ndarray], local_arrays: list[np.ndarray], scale: float,
           rng: np.random.Generator) -> list[np.ndarray]:
    """g + N(0, (scale·σ)²) per tensor, σ the standard deviation of that tensor's honest update l − g."""
    out = []
    for g, loc in zip(global_arrays, local_arrays):
        sigma = float(np.std(loc.astype(np.float64) - g))
        out.append((g + rng.normal(0.0, scale * sigma, size=g.shape)).astype(g.dtype))
    return out
