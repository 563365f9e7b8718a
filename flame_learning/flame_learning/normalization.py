"""What the policy sees and what it outputs, in the robot's units.

States and actions are scaled to [-1, 1] by the robot's fixed limits (not by data statistics),
so every client and the aggregator agree on them without sharing anything. The dataset (for
training) and the controller (for rollouts) both go through these functions, so the policy
always sees the same numbers and pixels in both.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from flame_transport.panda_spec import JOINT_LIMITS, VELOCITY_LIMITS

_JOINT_MID = JOINT_LIMITS.mean(axis=1)
_JOINT_HALF_RANGE = (JOINT_LIMITS[:, 1] - JOINT_LIMITS[:, 0]) / 2

# What the policy learns to output (PolicyConfig.labels):
#   commanded  the commands the expert sent, scaled to [-1, 1] by the Panda's velocity limits, gripper ±1;
#   elsa       ELSA's (dataset_loader.py): the joint velocities measured at the observation, rad/s,
#              unscaled, and the next observation's gripper state, 0/1 (1 open); at rollout the joint
#              output clamped to ±1 rad/s and the gripper open where (p + 1) / 2 > 0.5 (RLBench's Discrete).
LABELS = ("commanded", "elsa")
ELSA_VELOCITY_CLAMP = 1.0  # rad/s


def normalize_state(arm_positions: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(N, 7) joint positions and (N,) gripper flags (1 open) -> (N, 8) in [-1, 1]."""
    joints = (np.asarray(arm_positions, dtype=np.float64) - _JOINT_MID) / _JOINT_HALF_RANGE
    return np.concatenate([joints, (2.0 * np.asarray(gripper, dtype=np.float64) - 1.0)[..., None]], axis=-1) \
        .astype(np.float32)


def normalize_action(velocities: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(N, 7) joint velocities (rad/s) and (N,) gripper commands -> (N, 8) in [-1, 1]."""
    joints = np.asarray(velocities, dtype=np.float64) / VELOCITY_LIMITS
    return np.concatenate([joints, (2.0 * np.asarray(gripper, dtype=np.float64) - 1.0)[..., None]], axis=-1) \
        .astype(np.float32)


def label_actions(labels: str, measured: np.ndarray, commanded: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """An episode's (T, 8) training targets: `measured` (T, 7) joint velocities at each observation,
    `commanded` (T, 7) the velocity commands then sent, `gripper` (T,) the gripper commands (the next
    observation's gripper state), all in the robot's units."""
    if labels == "commanded":
        return normalize_action(commanded, gripper)
    if labels == "elsa":
        return np.concatenate([np.asarray(measured, dtype=np.float64),
                               np.asarray(gripper, dtype=np.float64)[..., None]], axis=-1).astype(np.float32)
    raise ValueError(f"labels must be one of {', '.join(LABELS)}, got {labels!r}")


def action_to_command(action: np.ndarray, labels: str = "commanded") -> tuple[np.ndarray, float]:
    """A policy output (8,) -> joint velocities (rad/s) and a gripper command (0 or 1)."""
    action = np.asarray(action, dtype=np.float64)
    if labels == "elsa":
        return np.clip(action[:7], -ELSA_VELOCITY_CLAMP, ELSA_VELOCITY_CLAMP), \
            1.0 if (action[7] + 1.0) / 2.0 > 0.5 else 0.0
    return action[:7] * VELOCITY_LIMITS, 1.0 if action[7] >= 0.0 else 0.0


def raw_actions(actions: torch.Tensor, labels: str = "commanded") -> torch.Tensor:
    """Actions (N, 8) -> the robot's units as ELSA stores them: joint velocities in rad/s and the gripper
    in [0, 1] (1 open). A scaled policy output maps to a gripper value between the two commands."""
    if labels == "elsa":
        return actions
    limits = torch.as_tensor(VELOCITY_LIMITS, dtype=actions.dtype, device=actions.device)
    return torch.cat([actions[:, :7] * limits, (actions[:, 7:] + 1.0) / 2.0], dim=1)


def scaled_actions(actions: torch.Tensor, labels: str = "commanded") -> torch.Tensor:
    """Actions (N, 8) -> scaled to [-1, 1] by the Panda's velocity limits, the gripper ±1: the units of
    our RMSE (scaled), whatever the policy learnt."""
    if labels == "commanded":
        return actions
    limits = torch.as_tensor(VELOCITY_LIMITS, dtype=actions.dtype, device=actions.device)
    return torch.cat([actions[:, :7] / limits, actions[:, 7:] * 2.0 - 1.0], dim=1)


def prepare_images(images: np.ndarray, size: int) -> torch.Tensor:
    """(N, H, W, C) uint8 frames -> (N, C, size, size) uint8, area-resampled when sizes differ (C: 3 for
    each camera view, stacked).
    Kept as uint8 (a quarter of the memory) until a batch enters the policy (`pixels`)."""
    tensor = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2)
    if tensor.shape[-1] != size or tensor.shape[-2] != size:
        tensor = F.interpolate(tensor.float(), size=(size, size), mode="area").round().clamp(0, 255).to(torch.uint8)
    return tensor.contiguous()


def pixels(images: torch.Tensor) -> torch.Tensor:
    """A batch of prepared uint8 images -> the policy's image input, float in [-1, 1] (ELSA normalises
    with mean 0.5 and std 0.5 per channel)."""
    return images.float().div_(127.5).sub_(1.0)
