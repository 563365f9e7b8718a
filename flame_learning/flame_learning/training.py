"""Local behaviour cloning (MSE on normalised actions, Adam; as in the paper) and action RMSE."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from .dataset import Samples
from .normalization import pixels


@dataclass(frozen=True)
class TrainConfig:
    local_epochs: int = 1
    batch_size: int = 32
    learning_rate: float = 1e-4   # the paper's; ELSA's config: 1e-3 with weight decay 1e-5
    weight_decay: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.local_epochs < 1 or self.batch_size < 1:
            raise ValueError(f"local_epochs and batch_size must be at least 1, got {self.local_epochs}, "
                             f"{self.batch_size}")
        if not self.learning_rate > 0 or self.weight_decay < 0:
            raise ValueError(f"learning_rate must be positive and weight_decay non-negative, got "
                             f"{self.learning_rate}, {self.weight_decay}")

    @classmethod
    def from_flower(cls, config, seed: int) -> "TrainConfig":
        """From a Flower ConfigRecord (keys local-epochs, batch-size, learning-rate, weight-decay)."""
        get = lambda key, default: config[key] if key in config else default  # noqa: E731
        return cls(local_epochs=int(get("local-epochs", cls.local_epochs)),
                   batch_size=int(get("batch-size", cls.batch_size)),
                   learning_rate=float(get("learning-rate", cls.learning_rate)),
                   weight_decay=float(get("weight-decay", cls.weight_decay)), seed=seed)


def train(model: nn.Module, data: Samples, config: TrainConfig,
          on_epoch: Callable[[int, float], None] | None = None) -> float:
    """Train in place; returns the mean loss of the last epoch."""
    if len(data) == 0:
        raise ValueError("no training samples")
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    loss_fn = nn.MSELoss()
    model.train()
    epoch_loss = float("nan")
    for epoch in range(config.local_epochs):
        order = torch.randperm(len(data), generator=generator)
        total, seen = 0.0, 0
        for start in range(0, len(data), config.batch_size):
            batch = order[start:start + config.batch_size]
            prediction = model(pixels(data.images[batch]), data.states[batch])
            loss = loss_fn(prediction, data.actions[batch])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += loss.item() * len(batch)
            seen += len(batch)
        epoch_loss = total / seen
        if on_epoch is not None:
            on_epoch(epoch + 1, epoch_loss)
    return epoch_loss


@torch.no_grad()
def action_rmse(model: nn.Module, data: Samples, batch_size: int = 256) -> float:
    """Root mean squared error between predicted and expert actions (normalised units)."""
    if len(data) == 0:
        raise ValueError("no samples to evaluate")
    model.eval()
    squared = 0.0
    for start in range(0, len(data), batch_size):
        end = start + batch_size
        prediction = model(pixels(data.images[start:end]), data.states[start:end])
        squared += float(((prediction - data.actions[start:end]) ** 2).sum())
    return (squared / data.actions.numel()) ** 0.5
