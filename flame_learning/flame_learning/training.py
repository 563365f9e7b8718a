"""Local behaviour cloning (MSE on normalised actions, Adam; as in the paper) and the offline metrics:
our action RMSE on scaled actions, and ELSA's validation MSE on the robot's units."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from .augmentation import AUGMENTATIONS, COMBINE, NO_AUGMENTATION, augment, is_augmentation
from .dataset import Samples
from .knobs import at_least, check_knobs, knob, knobs, non_negative_finite, positive_finite
from .normalization import pixels, raw_actions, scaled_actions
from .objects import MAX_SCENES, ObjectSamples
from .policy import NO_OBJECTS

MAX_PRETRAIN_EPOCHS = 1000
PRETRAIN_SEED_SALT = 0x5CE7E  # pretraining draws from a generator of its own: BC's draws stay what they were


@dataclass(frozen=True)
class TrainConfig:
    local_epochs: int = knob(1, "local epochs per round", flag="epochs", **at_least(1), axis=True)
    batch_size: int = knob(32, "local training's batch size", **at_least(1))
    # The paper's; ELSA's config: 1e-3 with weight decay 1e-5.
    learning_rate: float = knob(1e-4, "the robots' Adam learning rate (the paper's: 1e-4)", **positive_finite(),
                                axis=True)
    weight_decay: float = knob(0.0, "the robots' Adam weight decay (the paper's: 0)", **non_negative_finite(),
                               axis=True)
    seed: int = 0
    augment: str = knob(NO_AUGMENTATION, "image augmentation in local training, beyond the paper: random_shift, "
                        "colour_jitter, both joined by '+', or none (the paper's); flame_learning.augmentation",
                        valid=is_augmentation, expect=f"one of {', '.join(AUGMENTATIONS)}, or several of "
                        f"{', '.join(AUGMENTATIONS[1:])} joined by '{COMBINE}' (each once)", axis=True)
    # Beyond the paper: blanked (all zeros, the middle of the normalised range), the state cannot tell the
    # action, so the image has to; the paper blanks none.
    state_dropout: float = knob(0.0, "beyond the paper: the fraction of training frames whose state is blanked, "
                                "so the policy has to read the action from the image on them (0: the paper's)",
                                valid=lambda v: 0 <= v < 1, expect="at least 0, below 1", axis=True)
    # Beyond the paper, with a policy that has an object head (PolicyConfig.aux_objects): each batch of
    # demonstration frames comes with as many of these scenes, and the head's error on them is added to
    # the behaviour-cloning loss.
    aux_scenes: int = knob(0, "beyond the paper: labelled scenes each robot renders of its own environment (a "
                           "reset and a render each, about 10 ms) to train the object head on (0: none)",
                           valid=lambda v: 0 <= v <= MAX_SCENES, expect=f"0 to {MAX_SCENES}", axis=True)
    aux_weight: float = knob(1.0, "the object head's loss weight beside the behaviour-cloning loss",
                             **non_negative_finite(), axis=True)
    # Beyond the paper: before its first round's behaviour cloning, each robot trains the image encoder and the
    # object head on its scenes alone (pretrain_objects), so BC starts from an encoder that finds the objects.
    aux_pretrain_epochs: int = knob(0, "beyond the paper: epochs over its labelled scenes that each robot trains "
                                    "the image encoder and object head on, alone, before its round-1 behaviour "
                                    "cloning (0: none)", valid=lambda v: 0 <= v <= MAX_PRETRAIN_EPOCHS,
                                    expect=f"0 to {MAX_PRETRAIN_EPOCHS}", axis=True)

    def __post_init__(self):
        # Checked on the robot too: the train config comes from an aggregator that may lie (NaN, inf).
        check_knobs(self)

    def to_flower(self) -> dict:
        """The knobs as a Flower ConfigRecord's entries (local-epochs, batch-size, learning-rate, ...): what
        the aggregator sends every robot it instructs."""
        return {k.name.replace("_", "-"): getattr(self, k.name) for k in knobs(self)}

    @classmethod
    def from_flower(cls, config, seed: int) -> TrainConfig:
        """From a Flower ConfigRecord (to_flower's keys; a key not there is at its default)."""
        values = {k.name: k.kind(config[key]) for k in knobs(cls) if (key := k.name.replace("_", "-")) in config}
        return cls(**values, seed=seed)


@dataclass(frozen=True)
class TrainLosses:
    """The last epoch's mean losses: behaviour cloning's (the paper's train loss) and, with scenes, the
    object head's (flame_learning.objects' units, squared)."""

    behaviour: float
    objects: float | None = None


def train(model: nn.Module, data: Samples, config: TrainConfig,
          on_epoch: Callable[[int, float], None] | None = None, *, scenes: ObjectSamples | None = None,
          fused_adam: bool = True) -> TrainLosses:
    """Train in place, on the device the model's parameters are on; returns the last epoch's mean losses.

    Each batch is drawn and prepared on the CPU, where the seeded generator draws its order, augmentation
    and blanked states (so a device changes no random number), then moved to the model's device.
    `fused_adam` False takes torch's per-parameter Adam: the reference that tests and `./flame bench train`
    compare the fused kernel against (same update, rounded differently; 1.2-1.5x faster epochs on CPU).
    `scenes` (labelled scenes, for a policy with an object head) adds the head's loss, weighted by
    `config.aux_weight`, on as many scenes as each batch has frames, drawn after everything else a
    batch draws: without scenes, training is what it was, number for number."""
    if len(data) == 0:
        raise ValueError("no training samples")
    if scenes is not None and (model.config.aux_objects == NO_OBJECTS or not len(scenes)):
        raise ValueError("scenes to train on need a policy with an object head (aux_objects) and at least one "
                         "scene")
    device = model_device(model)
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay,
                                 fused=fused_adam)
    loss_fn = nn.MSELoss()
    model.train()
    losses = TrainLosses(float("nan"))
    for epoch in range(config.local_epochs):
        order = torch.randperm(len(data), generator=generator)
        total, object_total, seen = 0.0, 0.0, 0
        for start in range(0, len(data), config.batch_size):
            batch = order[start:start + config.batch_size]
            images = augment(pixels(data.images[batch]), config.augment, generator).to(device)
            states = blank_states(data.states[batch], config.state_dropout, generator).to(device)
            loss = loss_fn(model(images, states), data.actions[batch].to(device))
            total += loss.item() * len(batch)
            if scenes is not None:
                drawn = torch.randint(len(scenes), (len(batch),), generator=generator)
                views = augment(pixels(scenes.images[drawn]), config.augment, generator).to(device)
                object_loss = loss_fn(model.locate(model.encode(views)), scenes.offsets[drawn].to(device))
                object_total += object_loss.item() * len(batch)
                loss = loss + config.aux_weight * object_loss
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            seen += len(batch)
        losses = TrainLosses(total / seen, object_total / seen if scenes is not None else None)
        if on_epoch is not None:
            on_epoch(epoch + 1, losses.behaviour)
    return losses


def pretrain_objects(model: nn.Module, scenes: ObjectSamples, config: TrainConfig,
                     on_epoch: Callable[[int, float], None] | None = None, fused_adam: bool = True) -> float:
    """Train the image encoder(s) and the object head in place on the scenes alone, `config.aux_pretrain_epochs`
    epochs in batches of `config.batch_size` (augmented as BC's frames are), with the BC optimiser's settings;
    the last epoch's mean object loss. The action head and the state encoder are left as they are."""
    if model.config.aux_objects == NO_OBJECTS or not len(scenes):
        raise ValueError("pretraining needs a policy with an object head (aux_objects) and at least one scene")
    device = model_device(model)
    generator = torch.Generator().manual_seed(config.seed ^ PRETRAIN_SEED_SALT)
    optimizer = torch.optim.Adam(model.perception_parameters(), lr=config.learning_rate,
                                 weight_decay=config.weight_decay, fused=fused_adam)
    loss_fn = nn.MSELoss()
    model.train()
    mean = float("nan")
    for epoch in range(config.aux_pretrain_epochs):
        order = torch.randperm(len(scenes), generator=generator)
        total = 0.0
        for start in range(0, len(scenes), config.batch_size):
            batch = order[start:start + config.batch_size]
            views = augment(pixels(scenes.images[batch]), config.augment, generator).to(device)
            loss = loss_fn(model.locate(model.encode(views)), scenes.offsets[batch].to(device))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += loss.item() * len(batch)
        mean = total / len(scenes)
        if on_epoch is not None:
            on_epoch(epoch + 1, mean)
    return mean


def model_device(model: nn.Module) -> torch.device:
    """Where the model's parameters are (the caller moved it there: flame_learning.devices.resolve_device)."""
    return next(model.parameters()).device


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
    """Both offline metrics of the policy on held-out demonstrations, in one pass over batches of 32, on the
    model's device. Forward batches of 32 are kept: larger ones (128, 512) were no faster on the CPU
    (`./flame bench train`'s notes), and neither was inference_mode."""
    if len(data) == 0:
        raise ValueError("no samples to evaluate")
    model.eval()
    device, labels = model_device(model), model.config.labels
    squared, batch_means, batches = 0.0, 0.0, 0
    for start in range(0, len(data), ELSA_BATCH_SIZE):
        end = start + ELSA_BATCH_SIZE
        prediction = model(pixels(data.images[start:end].to(device)), data.states[start:end].to(device))
        target = data.actions[start:end].to(device)
        squared += float(((scaled_actions(prediction, labels) - scaled_actions(target, labels)) ** 2).sum())
        batch_means += float(((raw_actions(prediction, labels) - raw_actions(target, labels)) ** 2).mean())
        batches += 1
    return OfflineMetrics(rmse=(squared / data.actions.numel()) ** 0.5, mse_raw=batch_means / batches)


def action_rmse(model: nn.Module, data: Samples) -> float:
    """Root mean squared error between predicted and expert actions (scaled units)."""
    return offline_metrics(model, data).rmse
