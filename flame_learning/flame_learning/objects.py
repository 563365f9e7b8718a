"""Where the task's objects are, relative to the gripper: labels for training a policy's perception.

FLAME's policies fail where the task needs an object found precisely (the spatula's handle, the target peg):
the image encoder learns from actions alone where things are. A robot can also teach it directly. Its sim
knows every object's position, so a scene of its own environment — a reset and a render, no expert
rollout — is a labelled example: the image, and each key object of the task (`Task.key_objects`) as an
offset from the gripper's tool centre point, in world axes (the front camera is fixed in the world, so an
offset is the same relation in the image wherever the arm is), divided by OBJECT_SCALE. The scale is fixed,
not fitted per robot, because a head predicting offsets is averaged across the fleet.

With a wrist camera the same relation is better said in the gripper's own axes (`axes="hand"`): the camera
turns with the hand, so what its frame shows of an object is the offset in the hand's frame, whatever the
hand's orientation in the world.

`render_scenes` draws such scenes from one environment, with the arm in poses taken from the robot's own
demonstrations (at its home pose every offset would be the object's position shifted by one constant).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from .normalization import prepare_images

if TYPE_CHECKING:  # the policy imports OBJECT_DIM from here, and a policy needs no simulator
    from flame_sim.envs import EnvSpec
    from flame_sim.sim import FlameSim

OBJECTS_PER_TASK = 2  # every task names two, so one head serves every task
OBJECT_DIM = 3 * OBJECTS_PER_TASK
OBJECT_SCALE = 0.25  # metres: offsets on the table are within about ±1 of it
MAX_SCENES = 20_000  # what one robot renders at most (about 10 ms each on these cores)
WORLD_AXES, HAND_AXES = "world", "hand"


def object_offsets(sim: FlameSim, axes: str = WORLD_AXES) -> np.ndarray:
    """(OBJECT_DIM,) float32: each key object's position minus the tool centre point's, in world axes or
    (`axes` "hand") the tool centre point's own, in OBJECT_SCALE units, in the order the task names them."""
    if axes not in (WORLD_AXES, HAND_AXES):
        raise ValueError(f"axes must be '{WORLD_AXES}' or '{HAND_AXES}', got {axes!r}")
    tcp, rotation = sim.tcp_pose()
    positions = list(sim.task.key_objects(sim).values())
    if len(positions) != OBJECTS_PER_TASK:
        raise ValueError(f"{sim.task.name} names {len(positions)} key objects, not {OBJECTS_PER_TASK}")
    offsets = [p - tcp for p in positions]
    if axes == HAND_AXES:
        offsets = [rotation.T @ o for o in offsets]  # the rotation's columns are the hand's axes in the world
    return (np.concatenate(offsets) / OBJECT_SCALE).astype(np.float32)


@dataclass(frozen=True)
class LabelledScenes:
    images: np.ndarray   # (N, S, S, 3) uint8, as the camera renders them
    offsets: np.ndarray  # (N, OBJECT_DIM) float32, object_offsets of each (in the axes asked)


@dataclass(frozen=True)
class ObjectSamples:
    """Labelled scenes as training takes them (flame_learning.training.train's `scenes`)."""

    images: torch.Tensor   # (N, 3, S, S) uint8 at the policy's image size (normalization.prepare_images)
    offsets: torch.Tensor  # (N, OBJECT_DIM) float32

    def __len__(self) -> int:
        return len(self.offsets)

    @classmethod
    def of(cls, scenes: LabelledScenes, image_size: int) -> ObjectSamples:
        return cls(prepare_images(scenes.images, image_size), torch.from_numpy(scenes.offsets))


def render_scenes(spec: EnvSpec, count: int, poses: np.ndarray, seed: int = 0,
                  image_size: int = 128, cameras: tuple[str, ...] = ("front",),
                  axes: str = WORLD_AXES) -> LabelledScenes:
    """`count` scenes of the environment `spec`: objects placed as a new episode of it would place them
    (flame_sim.envs.scene_seed: never a demonstration's or a rollout's placement), the arm in a pose drawn
    from `poses` ((M, 8): 7 joint angles and the gripper, 1 open), rendered by each of `cameras` (a policy's
    `PolicyConfig.views`, stacked on the channel axis) at `image_size` pixels. `seed` decides which pose goes
    with which scene; labels in `axes` (object_offsets). The sim is made and closed here, on the calling thread
    (a renderer's GL context is bound to the thread that made it)."""
    from flame_sim.envs import scene_seed
    from flame_sim.sim import FlameSim
    from flame_sim.tasks import make_task

    if not 0 < count <= MAX_SCENES:
        raise ValueError(f"scenes: {count}; between 1 and {MAX_SCENES}")
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 8 or len(poses) == 0 or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses: expected (M, 8) finite joint angles and gripper, got shape {poses.shape}")
    rng = np.random.default_rng(seed)
    drawn = rng.integers(len(poses), size=count)
    sim = FlameSim(make_task(spec.task), spec.factors, image_size=image_size)
    images = np.empty((count, image_size, image_size, 3 * len(cameras)), np.uint8)
    offsets = np.empty((count, OBJECT_DIM), np.float32)
    try:
        for k in range(count):
            sim.reset_scene(scene_seed(spec.seed, k))
            sim.pose_arm(poses[drawn[k], :7], poses[drawn[k], 7])
            images[k] = np.concatenate([sim.render(camera) for camera in cameras], axis=2)
            offsets[k] = object_offsets(sim, axes)
    finally:
        sim.close()
    return LabelledScenes(images, offsets)
