"""Behaviour-cloning samples from demonstration bags.

A sample is (image_t, state_t, action_t): the camera frame and joint state the robot
published after t commands, and the command the expert then sent. States and actions are
scaled to [-1, 1] by the robot's fixed limits (not by data statistics), so every client and
the aggregator agree on them without sharing anything.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from rosbags.rosbag2 import Reader

from flame_sim import panda

from . import bags

_JOINT_MID = panda.JOINT_LIMITS.mean(axis=1)
_JOINT_HALF_RANGE = (panda.JOINT_LIMITS[:, 1] - panda.JOINT_LIMITS[:, 0]) / 2


def normalize_state(arm_positions: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(N, 7) joint positions and (N,) gripper flags (1 open) -> (N, 8) in [-1, 1]."""
    joints = (np.asarray(arm_positions, dtype=np.float64) - _JOINT_MID) / _JOINT_HALF_RANGE
    return np.concatenate([joints, (2.0 * np.asarray(gripper, dtype=np.float64) - 1.0)[..., None]], axis=-1) \
        .astype(np.float32)


def normalize_action(velocities: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(N, 7) joint velocities (rad/s) and (N,) gripper commands -> (N, 8) in [-1, 1]."""
    joints = np.asarray(velocities, dtype=np.float64) / panda.VELOCITY_LIMITS
    return np.concatenate([joints, (2.0 * np.asarray(gripper, dtype=np.float64) - 1.0)[..., None]], axis=-1) \
        .astype(np.float32)


def action_to_command(action: np.ndarray) -> tuple[np.ndarray, float]:
    """A policy output (8,) in [-1, 1] -> joint velocities (rad/s) and a gripper command (0 or 1)."""
    action = np.asarray(action, dtype=np.float64)
    return action[:7] * panda.VELOCITY_LIMITS, 1.0 if action[7] >= 0.0 else 0.0


def prepare_images(images: np.ndarray, size: int) -> torch.Tensor:
    """(N, H, W, 3) uint8 frames -> (N, 3, size, size) uint8, area-resampled when sizes differ.
    Training and evaluation both go through here, so the policy always sees the same pixels."""
    tensor = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2)
    if tensor.shape[-1] != size or tensor.shape[-2] != size:
        tensor = F.interpolate(tensor.float(), size=(size, size), mode="area").round().clamp(0, 255).to(torch.uint8)
    return tensor.contiguous()


@dataclass(frozen=True)
class Episode:
    images: np.ndarray          # (T+1, H, W, 3) uint8
    arm_positions: np.ndarray   # (T+1, 7)
    velocities: np.ndarray      # (T, 7) commanded, rad/s
    gripper: np.ndarray         # (T,) commanded, 1 open / 0 closed
    description: dict

    @property
    def steps(self) -> int:
        return len(self.velocities)

    def states(self) -> np.ndarray:
        """State before each command: the gripper flag is the command in force (open at the start)."""
        in_force = np.concatenate([[1.0], self.gripper[:-1]]) if self.steps else np.ones(0)
        return normalize_state(self.arm_positions[:self.steps], in_force)

    def actions(self) -> np.ndarray:
        return normalize_action(self.velocities, self.gripper)


def _contract_topic(topic: str) -> str | None:
    return next((t for t in bags.TOPIC_TYPES if topic == t or topic.endswith("/" + t)), None)


@functools.lru_cache(maxsize=4096)
def _decode_cached(bag: str, _mtime_ns: int) -> Episode:
    frames, positions, velocities, gripper = [], [], [], []
    try:
        with Reader(bag) as reader:
            for connection, _stamp, raw in reader.messages():
                topic = _contract_topic(connection.topic)
                if topic not in (bags.IMAGE, bags.JOINT_STATES, bags.VELOCITY, bags.GRIPPER):
                    continue
                msg = bags.TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                if topic == bags.IMAGE:
                    if msg.encoding != "rgb8":
                        raise bags.BagError(f"{bag}: image encoding '{msg.encoding}', expected rgb8")
                    frames.append(np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.width, 3))
                elif topic == bags.JOINT_STATES:
                    positions.append(np.asarray(msg.position[:7], dtype=np.float64))
                elif topic == bags.VELOCITY:
                    velocities.append(np.asarray(msg.data, dtype=np.float64))
                else:
                    gripper.append(float(msg.data))
    except bags.BagError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags raises many types for a damaged file
        raise bags.BagError(f"cannot read bag {bag}: {type(err).__name__}: {err}") from None
    steps = len(velocities)
    if not frames or len(frames) != steps + 1 or len(positions) != steps + 1 or len(gripper) != steps:
        raise bags.BagError(f"bag {bag} is inconsistent: {len(frames)} images, {len(positions)} joint states, "
                            f"{steps} velocity and {len(gripper)} gripper commands (expected T+1, T+1, T, T)")
    if any(v.shape != (7,) for v in velocities):
        raise bags.BagError(f"bag {bag}: a velocity command does not hold 7 joint velocities")
    return Episode(np.stack(frames), np.stack(positions), np.stack(velocities).reshape(steps, 7),
                   np.asarray(gripper), bags.read_description(Path(bag)))


def decode_bag(bag: Path) -> Episode:
    """Decode one episode bag; a process decodes each bag once (cached while the file is unchanged)."""
    bag = Path(bag).resolve()
    mcap = next(bag.glob("*.mcap"), None)
    if mcap is None:
        raise bags.BagError(f"bag {bag} holds no .mcap file")
    return _decode_cached(str(bag), mcap.stat().st_mtime_ns)


@dataclass(frozen=True)
class Samples:
    images: torch.Tensor    # (N, 3, S, S) uint8
    states: torch.Tensor    # (N, 8) float32
    actions: torch.Tensor   # (N, 8) float32

    def __len__(self) -> int:
        return len(self.actions)


def samples_from(episodes: list[Episode], image_size: int) -> Samples:
    if not episodes:
        return Samples(torch.zeros(0, 3, image_size, image_size, dtype=torch.uint8), torch.zeros(0, 8),
                       torch.zeros(0, 8))
    return Samples(
        images=torch.cat([prepare_images(e.images[:e.steps], image_size) for e in episodes]),
        states=torch.from_numpy(np.concatenate([e.states() for e in episodes])),
        actions=torch.from_numpy(np.concatenate([e.actions() for e in episodes])),
    )


def load_episodes(directory: Path, limit: int | None = None) -> list[Episode]:
    """The complete episode bags of one environment folder, in episode order (the first `limit`
    of them if given); half-written bags are reported and skipped."""
    directory = Path(directory)
    if not directory.is_dir():
        raise bags.BagError(f"no demonstration folder {directory} (record demos with demo_recorder)")
    listing = bags.list_bags(directory)
    for half in listing.half_written:
        warnings.warn(f"skipping half-written bag {half}", stacklevel=2)
    if not listing.complete:
        raise bags.BagError(f"{directory} holds no complete demonstration bag")
    if limit is not None and len(listing.complete) < limit:
        raise bags.BagError(f"{directory} holds {len(listing.complete)} complete demonstration bag(s), "
                            f"{limit} wanted")
    return [decode_bag(b) for b in listing.complete[:limit]]


@dataclass(frozen=True)
class ClientData:
    train: Samples
    validation: Samples
    train_episodes: int
    validation_episodes: int


def split_episodes(episodes: list[Episode], validation_fraction: float, seed: int) -> tuple[list, list]:
    """Split by episode (frames of one episode are near-duplicates; splitting frames would leak)."""
    if not 0.0 <= validation_fraction < 1.0:
        raise ValueError(f"validation fraction must lie in [0, 1), got {validation_fraction}")
    held_out = 0 if len(episodes) < 2 or validation_fraction == 0 else \
        min(len(episodes) - 1, max(1, round(len(episodes) * validation_fraction)))
    order = np.random.default_rng(seed).permutation(len(episodes))
    return [episodes[i] for i in sorted(order[held_out:])], [episodes[i] for i in sorted(order[:held_out])]


def load_client_data(directory: Path, image_size: int, train_fraction: float = 0.9, seed: int = 0,
                     demos: int | None = None) -> ClientData:
    train, validation = split_episodes(load_episodes(directory, demos), 1.0 - train_fraction, seed)
    return ClientData(samples_from(train, image_size), samples_from(validation, image_size), len(train),
                      len(validation))
