"""Variation factors of an environment (FLAME Table I with Colosseum's ranges; docs/ARCHITECTURE.md, "Environments")."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .textures import CATALOGUE_SIZE

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Factors:
    background_texture: int
    table_texture: int
    object_texture: int
    table_color: RGB            # each channel in [0.25, 1]
    object_color: RGB           # each channel in [0, 1]
    light_color: RGB            # each channel in [0, 0.5], the same on every light
    camera_offset: RGB          # metres, each in [-0.05, 0.05]
    camera_rotation: RGB        # radians about x, y, z, each in [-0.05, 0.05]
    object_scale: float         # the task's manipulated-object size range; 1.0 where fixed
    # RLBench's task variation (Task.variations of them). FLAME's data is variation 0 of every task, as
    # RLBench's TaskEnvironment starts and as ELSA and The Colosseum record it: never drawn.
    variation: int = 0

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> Factors:
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**fields)


NEUTRAL = Factors(background_texture=0, table_texture=1, object_texture=2, table_color=(0.8, 0.7, 0.55),
                  object_color=(0.8, 0.1, 0.1), light_color=(0.45, 0.45, 0.45), camera_offset=(0.0, 0.0, 0.0),
                  camera_rotation=(0.0, 0.0, 0.0), object_scale=1.0)


def sample_factors(rng: np.random.Generator, scale_range: tuple[float, float]) -> Factors:
    rgb = lambda lo, hi: tuple(float(v) for v in rng.uniform(lo, hi, 3).round(4))  # noqa: E731
    textures = rng.integers(0, CATALOGUE_SIZE, 3)
    return Factors(
        background_texture=int(textures[0]), table_texture=int(textures[1]), object_texture=int(textures[2]),
        table_color=rgb(0.25, 1.0), object_color=rgb(0.0, 1.0), light_color=rgb(0.0, 0.5),
        camera_offset=rgb(-0.05, 0.05), camera_rotation=rgb(-0.05, 0.05),
        object_scale=float(round(rng.uniform(*scale_range), 4)),
    )
