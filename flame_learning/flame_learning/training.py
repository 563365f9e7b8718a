"""Local behaviour cloning (MSE on normalised actions, Adam; as in the paper) and the offline metrics:
our action RMSE on scaled actions, and ELSA's validation MSE on the robot's units."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from .augmentation import NO_AUGMENTATION, augment, check_augmentation
from .dataset import Samples
from .normalization import pixels, raw_actions


@dataclass(frozen=True)
class TrainConfig:
    local_epochs: int = 1
    batch_size: int = 32
    learning_rate: float = 1e-4   # the paper's; ELSA's config: 1e-3 with weight decay 1e-5
    weight_decay: float = 0.0
    seed: int = 0
    augment: str = NO_AUGMENTATION  # flame_learning.augmentation; the paper trains without
    # Beyond the paper: the fraction of training frames whose state is blanked (all zeros, the middle of
    # the normalised range), so the image has to tell the action on them; the paper blanks none.
    state_dropout: float = 0.0

    def __post_init__(self):
        if self.local_epochs < 1 or self.batch_size < 1:
            raise ValueError(f"local_epochs and batch_size must be at least 1, got {self.local_epochs}, "
                             f"{self.batch_size}")
        # Checked on the robot too: the train config comes from an aggregator that may lie (NaN, inf).
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0) or \
                not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"learning_rate must be positive and finite, and weight_decay non-negative and "
                             f"finite, got {self.learning_rate}, {self.weight_decay}")
        check_augmentation(self.augment)
        if not 0 <= self.state_dropout < 1:
            raise ValueError(f"state_dropout must be in [0, 1), got {self.state_dropout}")

    @classmethod
    def from_flower(cls, config, seed: int) -> "TrainConfig":
        """From a Flower ConfigRecord (keys local-epochs, batch-size, learning-rate, weight-decay, augment,
        state-dropout)."""
        get = lambda key, default: config[key] if key in config else default  # noqa: E731
        return cls(local_epochs=int(get("local-epochs", cls.local_epochs)),
                   batch_size=int(get("batch-size", cls.batch_size)),
                   learning_rate=float(get("learning-rate", cls.learning_rate)),
                   weight_decay=float(get("weight-decay", cls.weight_decay)),
                   augment=str(get("augment", cls.augment)),
                   state_dropout=float(get("state-dropout", cls.state_dropout)), seed=seed)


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
            images = augment(pixels(data.images[batch]), config.augment, generator)
            prediction = model(images, blank_states(data.states[batch], config.state_dropout, generator))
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


def blank_states(states: torch.Tensor, fraction: float, generator: torch.Generator) -> torch.Tensor:
    """The states with each row zeroed with probability `fraction` (drawn from `generator`)."""
    if fraction == 0:
        return states
    kept = torch.rand(len(states), 1, generator=generator) >= fraction
    return states * kept


# ELSA's validation loader (dataset_config.yaml: batch_size 32, not shuffled); its metric is a mean of batch means.
ELSA_BATCH_SIZE = 32


@dataclass(frozen=True)
class OfflineMetrics:
    rmse: float     # ours: root mean squared error on actions scaled to [-1, 1], gripper as ±1
    mse_raw: float  # ELSA's `validate_one_epoch` ("RMSE" in the paper): the mean over batches of 32 of
    #                 nn.MSELoss on raw actions (joint velocities in rad/s, gripper 0/1), no square root


@torch.no_grad()
def offline_metrics(model: nn.Module, data: Samples) -> OfflineMetrics:
    """Both offline metrics of the policy on held-out demonstrations, in one pass over batches of 32."""
    if len(data) == 0:
        raise ValueError("no samples to evaluate")
    model.eval()
    squared, batch_means, batches = 0.0, 0.0, 0
    for start in range(0, len(data), ELSA_BATCH_SIZE):
        end = start + ELSA_BATCH_SIZE
        prediction = model(pixels(data.images[start:end]), data.states[start:end])
        target = data.actions[start:end]
        squared += float(((prediction - target) ** 2).sum())
        batch_means += float(((raw_actions(prediction) - raw_actions(target)) ** 2).mean())
        batches += 1
    return OfflineMetrics(rmse=(squared / data.actions.numel()) ** 0.5, mse_raw=batch_means / batches)


def action_rmse(model: nn.Module, data: Samples) -> float:
    """Root mean squared error between predicted and expert actions (scaled units)."""
    return offline_metrics(model, data).rmse
