"""The FLAME paper's behaviour-cloning policy (docs/ARCHITECTURE.md, "The policy")."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PolicyConfig:
    image_size: int = 128
    state_dim: int = 8
    action_dim: int = 8


class BCPolicy(nn.Module):
    """RGB image -> CNN (32, 64, 128; 3x3, stride 2) -> FC 256; state -> MLP 256 -> 128;
    concatenated (384) -> FC 512 -> action with Tanh (actions are normalised to [-1, 1]).
    About 8.7 M parameters at 128x128."""

    def __init__(self, config: PolicyConfig = PolicyConfig()):
        super().__init__()
        self.config = config
        if config.image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {config.image_size}")
        feature = config.image_size // 8
        self.image_encoder = nn.Sequential(
            nn.Conv2d(3, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, 128, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(128 * feature * feature, 256), nn.ReLU(),
        )
        self.state_encoder = nn.Sequential(
            nn.Linear(config.state_dim, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU(),
        )
        self.head = nn.Sequential(nn.Linear(256 + 128, 512), nn.ReLU(), nn.Linear(512, config.action_dim), nn.Tanh())

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """image: (B, 3, H, W) in [0, 1] (see normalization.pixels); state: (B, state_dim) normalised."""
        return self.head(torch.cat([self.image_encoder(image), self.state_encoder(state)], dim=1))


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def make_policy(image_size: int = 128) -> BCPolicy:
    """The policy at `image_size`, seeded so every process builds the same initial weights."""
    torch.manual_seed(0)
    return BCPolicy(PolicyConfig(image_size=image_size))
