"""The policy in the loop: camera frame and joint state in, joint velocities and gripper out."""

from __future__ import annotations

import numpy as np
import torch

from .normalization import action_to_command, normalize_state, pixels, prepare_images


class PolicyController:
    """Drives a robot with a BC policy, keeping the gripper flag the policy was trained on
    (the gripper command in force, open at the start of an episode)."""

    def __init__(self, model: torch.nn.Module):
        self.model = model.eval()
        self.image_size = model.config.image_size
        self.gripper_in_force = 1.0

    def reset(self) -> None:
        self.gripper_in_force = 1.0

    @torch.no_grad()
    def act(self, image: np.ndarray, arm_positions: np.ndarray) -> tuple[np.ndarray, float]:
        image_input = pixels(prepare_images(image[None], self.image_size))
        state = torch.from_numpy(normalize_state(np.asarray(arm_positions)[None, :7],
                                                 np.array([self.gripper_in_force])))
        velocity, gripper = action_to_command(self.model(image_input, state)[0].numpy())
        self.gripper_in_force = gripper
        return velocity, gripper
