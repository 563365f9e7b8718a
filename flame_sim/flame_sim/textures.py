"""A deterministic catalogue of procedural textures (MuJoCo built-ins with sampled colours).

Colosseum draws from 212 image textures; ours are generated, so nothing is shipped, and the
catalogue is the same on every machine: entry k always renders the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CATALOGUE_SIZE = 256
_BUILTINS = ("checker", "gradient", "flat")
_MARKS = ("none", "edge", "cross", "random")


@dataclass(frozen=True)
class Texture:
    index: int
    builtin: str
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    mark: str
    markrgb: tuple[float, float, float]
    random: float
    repeat: int

    def mjcf(self, name: str, kind: str = "2d", size: int = 64) -> str:
        fmt = lambda c: " ".join(f"{v:.3f}" for v in c)  # noqa: E731
        extra = f' random="{self.random:.3f}"' if self.mark == "random" else ""
        return (f'<texture name="{name}" type="{kind}" builtin="{self.builtin}" rgb1="{fmt(self.rgb1)}" '
                f'rgb2="{fmt(self.rgb2)}" mark="{self.mark}" markrgb="{fmt(self.markrgb)}" '
                f'width="{size}" height="{size}"{extra}/>')


def texture(index: int) -> Texture:
    if not 0 <= index < CATALOGUE_SIZE:
        raise ValueError(f"texture index {index} outside the catalogue (0..{CATALOGUE_SIZE - 1})")
    rng = np.random.default_rng([20250, index])
    return Texture(
        index=index,
        builtin=_BUILTINS[index % len(_BUILTINS)],
        rgb1=tuple(rng.uniform(0, 1, 3).round(3)),
        rgb2=tuple(rng.uniform(0, 1, 3).round(3)),
        mark=_MARKS[(index // len(_BUILTINS)) % len(_MARKS)],
        markrgb=tuple(rng.uniform(0, 1, 3).round(3)),
        random=float(rng.uniform(0.01, 0.3)),
        repeat=int(rng.integers(1, 6)),
    )
