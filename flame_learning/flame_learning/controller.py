"""The policy in the loop: camera frames and joint states in, joint velocities and gripper commands out.

One robot or many in lockstep go through the same code: a single robot is a batch of one, so the
sequential and the batched rollouts prepare every input and read every output the same way."""

from __future__ import annotations

import numpy as np
import torch

from .normalization import action_to_command, normalize_state, pixels, prepare_images

# Every forward takes exactly this many rows (a short batch padded, a long one in chunks). Torch's CPU
# kernels pick their algorithm by shape: the same frame forwarded in a batch of 1, 3 or 25 comes out
# up to ~1e-6 apart, and a rollout amplifies that into another episode. At one shape, a robot's
# commands never depend on how many robots share its forward, so an episode is the same whether it
# ran alone, beside others or on a machine with more workers (tests/test_batched_rollout.py).
FORWARD_ROWS = 8


class BatchController:
    """Drives `robots` robots at once with a BC policy, one forward per control step, keeping for each
    the gripper flag the policy was trained on (the gripper command in force, open at the start of an
    episode)."""

    def __init__(self, model: torch.nn.Module, robots: int = 1, to_command=action_to_command):
        self.model = model.eval()
        self.image_size, self.labels = model.config.image_size, model.config.labels
        self.device = next(model.parameters()).device
        self.gripper_in_force = np.ones(robots)
        self.to_command = to_command  # (action, labels) -> (velocity, gripper): the robot's actuation

    def reset(self, robot: int | None = None) -> None:
        """A new episode for `robot` (None: for every one)."""
        if robot is None:
            self.gripper_in_force[:] = 1.0
        else:
            self.gripper_in_force[robot] = 1.0

    @torch.inference_mode()
    def act_batch(self, images: np.ndarray, arm_positions: np.ndarray,
                  robots: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, H, W, 3) frames and (N, 7) joint positions of `robots` (None: all, in order) -> (N, 7)
        joint velocities (rad/s) and (N,) gripper commands, which become those robots' flags."""
        robots = list(range(len(self.gripper_in_force))) if robots is None else robots
        image_input = pixels(prepare_images(images, self.image_size).to(self.device))
        state = torch.from_numpy(normalize_state(np.asarray(arm_positions)[:, :7], self.gripper_in_force[robots]))
        actions = fixed_shape_forward(self.model, image_input, state.to(self.device)).cpu().numpy()
        commands = [self.to_command(action, self.labels) for action in actions]
        velocities = np.stack([velocity for velocity, _ in commands])
        grippers = np.array([gripper for _, gripper in commands])
        self.gripper_in_force[robots] = grippers
        return velocities, grippers


class PolicyController(BatchController):
    """Drives one robot: a batch of one."""

    def __init__(self, model: torch.nn.Module, to_command=action_to_command):
        super().__init__(model, robots=1, to_command=to_command)

    def act(self, image: np.ndarray, arm_positions: np.ndarray) -> tuple[np.ndarray, float]:
        velocities, grippers = self.act_batch(image[None], np.asarray(arm_positions)[None])
        return velocities[0], float(grippers[0])


def fixed_shape_forward(model: torch.nn.Module, images: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
    """model(images, states), computed FORWARD_ROWS rows at a time (the last chunk padded with copies
    of its first row), so each row's output is the same whatever the batch around it."""
    outputs = []
    for start in range(0, len(images), FORWARD_ROWS):
        chunk_images, chunk_states = images[start:start + FORWARD_ROWS], states[start:start + FORWARD_ROWS]
        real = len(chunk_images)
        if real < FORWARD_ROWS:
            pad = FORWARD_ROWS - real
            chunk_images = torch.cat([chunk_images, chunk_images[:1].expand(pad, *chunk_images.shape[1:])])
            chunk_states = torch.cat([chunk_states, chunk_states[:1].expand(pad, *chunk_states.shape[1:])])
        outputs.append(model(chunk_images, chunk_states)[:real])
    return torch.cat(outputs)
