"""Behaviour-cloning samples from demonstration bags.

A sample is (image_t, state_t, action_t): the camera frame and joint state the robot
published after t commands, and the command the expert then sent. States and actions are
scaled to [-1, 1] by `normalization`, the same functions the controller uses in rollouts.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from rosbags.rosbag2 import Reader

from flame_transport import robot_contract as contract

from . import bags
from .normalization import normalize_action, normalize_state, prepare_images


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


def _contract_topic(recorded_name: str) -> contract.Topic | None:
    """The contract topic a bag connection holds: recorded under its full graph name
    (`/robot_3/joint_states`), whatever the robot's namespace was."""
    return next((t for t in bags.RECORDED_TOPICS if recorded_name == t.name or recorded_name.endswith("/" + t.name)),
                None)


@functools.lru_cache(maxsize=4096)
def _decode_cached(bag: str, _mtime_ns: int) -> Episode:
    frames, positions, velocities, gripper = [], [], [], []
    try:
        with Reader(bag) as reader:
            for connection, _stamp, raw in reader.messages():
                topic = _contract_topic(connection.topic)
                if topic not in (contract.IMAGE, contract.JOINT_STATES, contract.VELOCITY_COMMAND,
                                 contract.GRIPPER_COMMAND):
                    continue
                msg = bags.TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                if topic == contract.IMAGE:
                    if msg.encoding != "rgb8":
                        raise bags.BagError(f"{bag}: image encoding '{msg.encoding}', expected rgb8")
                    frames.append(np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.width, 3))
                elif topic == contract.JOINT_STATES:
                    positions.append(np.asarray(msg.position[:7], dtype=np.float64))
                elif topic == contract.VELOCITY_COMMAND:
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
