"""Behaviour-cloning samples from demonstration bags.

A sample is (image_t, state_t, action_t): the camera frame and joint state the robot
published after t commands, and the command the expert then sent. States and actions are
scaled to [-1, 1] by `normalization`, the same functions the controller uses in rollouts.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from rosbags.rosbag2 import Reader

from flame_transport import robot_contract as contract

from . import bags
from .normalization import label_actions, normalize_state, prepare_images


@dataclass(frozen=True)
class Episode:
    images: np.ndarray          # (T+1, H, W, 3) uint8
    arm_positions: np.ndarray   # (T+1, 7)
    velocities: np.ndarray      # (T, 7) commanded, rad/s
    gripper: np.ndarray         # (T,) commanded, 1 open / 0 closed
    description: dict
    measured_velocities: np.ndarray | None = None  # (T+1, 7) rad/s, from joint_states (None: the bag has none)
    source: str = ""                                 # the bag it was decoded from
    wrist_images: np.ndarray | None = None          # (T+1, H, W, 3) uint8 (None: no wrist camera recorded)

    @property
    def steps(self) -> int:
        return len(self.velocities)

    def frames(self, views: tuple[str, ...] = ("front",)) -> np.ndarray:
        """(T+1, H, W, 3 × views): each step's frames of the cameras `views` (a policy's
        PolicyConfig.views), stacked on the channel axis in that order."""
        by_camera = {"front": self.images, "wrist": self.wrist_images}
        missing = [v for v in views if by_camera.get(v) is None]
        if missing:
            raise bags.BagError(f"{self.source or 'an episode'} holds no {', '.join(missing)} camera frames "
                                f"(record with the wrist camera on: the sim node's and recorder's wrist_camera)")
        return by_camera[views[0]] if len(views) == 1 else np.concatenate([by_camera[v] for v in views], axis=3)

    def poses(self) -> np.ndarray:
        """(T, 8): the arm's joint positions before each command and the gripper flag then in force (the
        command before it; open at the start)."""
        in_force = np.concatenate([[1.0], self.gripper[:-1]]) if self.steps else np.ones(0)
        return np.column_stack([self.arm_positions[:self.steps], in_force])

    def states(self) -> np.ndarray:
        """The policy's state input before each command (poses, normalised)."""
        poses = self.poses()
        return normalize_state(poses[:, :7], poses[:, 7])

    def actions(self, labels: str = "commanded") -> np.ndarray:
        """The training targets (normalization.label_actions)."""
        if labels == "elsa" and self.measured_velocities is None:
            raise ValueError(f"labels 'elsa' need the joint velocities measured at each step, and this episode's "
                             f"joint_states hold none ({self.source or 'no bag named'})")
        measured = None if self.measured_velocities is None else self.measured_velocities[:self.steps]
        return label_actions(labels, measured, self.velocities, self.gripper)


STREAMS = (contract.IMAGE, contract.JOINT_STATES, contract.VELOCITY_COMMAND, contract.GRIPPER_COMMAND,
           contract.WRIST_IMAGE)  # the last only in bags with the wrist camera
GRIPPER_AT_START = 1.0  # open, until a bag's first gripper command (ELSA's convention: 1 open)


@dataclass(frozen=True)
class BagTopics:
    """Which recorded topics hold the robot contract's streams. By default the contract's own names
    under any namespace (`/robot_3/joint_states`); a bag recorded from another driver names its own
    (e.g. image=/camera/color/image_raw)."""

    image: str = ""
    joint_states: str = ""
    velocity_command: str = ""
    gripper_command: str = ""
    wrist_image: str = ""

    def stream_of(self, recorded_name: str) -> contract.Topic | None:
        given_names = (self.image, self.joint_states, self.velocity_command, self.gripper_command, self.wrist_image)
        for topic, given in zip(STREAMS, given_names):
            if recorded_name == given if given else (recorded_name == topic.name
                                                    or recorded_name.endswith("/" + topic.name)):
                return topic
        return None

    @classmethod
    def from_node_config(cls, config) -> BagTopics:
        """From a ClientApp's node config: topic-image, topic-joint-states, topic-velocity, topic-gripper,
        topic-wrist-image."""
        get = lambda key: str(config[key]) if key in config else ""  # noqa: E731
        return cls(image=get("topic-image"), joint_states=get("topic-joint-states"),
                   velocity_command=get("topic-velocity"), gripper_command=get("topic-gripper"),
                   wrist_image=get("topic-wrist-image"))


def _frame(msg, bag) -> np.ndarray:
    try:
        return contract.image_pixels(msg).copy()
    except ValueError as err:
        raise bags.BagError(f"{bag}: {err}") from None


def _arm_state(msg, bag) -> tuple[np.ndarray, np.ndarray | None]:
    """The 7 arm joints' positions and measured velocities (None where the message holds none), by name
    where the message names them (panda_joint1 … or fr3_joint1 …, in any order, fingers anywhere), else
    the first 7."""
    names = list(msg.name)
    if names:
        index = {name.rsplit("_", 1)[-1]: i for i, name in reversed(list(enumerate(names))) if "finger" not in name}
        missing = [f"joint{k}" for k in range(1, 8) if f"joint{k}" not in index]
        if missing:
            raise bags.BagError(f"{bag}: joint_states names {names[:9]}, without {', '.join(missing)}")
        order = [index[f"joint{k}"] for k in range(1, 8)]
    elif len(msg.position) < 7:
        raise bags.BagError(f"{bag}: a joint_states message holds {len(msg.position)} positions, 7 wanted")
    else:
        order = list(range(7))
    velocity = np.asarray(msg.velocity, dtype=np.float64)
    velocities = velocity[order] if len(velocity) > max(order) else None
    return np.asarray(msg.position, dtype=np.float64)[order], velocities


@functools.lru_cache(maxsize=4096)
def _decode_cached(bag: str, _mtime_ns: int, topics: BagTopics) -> Episode:
    streams: dict[contract.Topic, list] = {topic: [] for topic in STREAMS}  # (log time, value), in bag order
    try:
        with Reader(bag) as reader:
            for connection, stamp, raw in reader.messages():
                topic = topics.stream_of(connection.topic)
                if topic is None:
                    continue
                msg = bags.TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                if topic in (contract.IMAGE, contract.WRIST_IMAGE):
                    value = _frame(msg, bag)
                elif topic == contract.JOINT_STATES:
                    value = _arm_state(msg, bag)
                elif topic == contract.VELOCITY_COMMAND:
                    value = np.asarray(msg.data, dtype=np.float64)
                    if value.shape != (7,):
                        raise bags.BagError(f"bag {bag}: a velocity command holds {value.size} values, 7 wanted")
                else:
                    value = float(msg.data)
                streams[topic].append((stamp, value))
    except bags.BagError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags raises many types for a damaged file
        raise bags.BagError(f"cannot read bag {bag}: {type(err).__name__}: {err}") from None
    try:
        description = bags.read_description(Path(bag))
    except bags.BagError:
        description = {}  # a stock bag: no environment, no seeds
    if description:
        return _by_step(streams, description, bag)
    return _by_time(streams, bag)


def _by_step(streams: dict, description: dict, bag) -> Episode:
    """A lockstep robot's bag (ours): the k-th state of each topic is the state after k commands."""
    frames, joints, velocities, gripper, wrist = ([v for _t, v in streams[t]] for t in STREAMS)
    steps = len(velocities)
    if not frames or len(frames) != steps + 1 or len(joints) != steps + 1 or len(gripper) != steps:
        raise bags.BagError(f"bag {bag} is inconsistent: {len(frames)} images, {len(joints)} joint states, "
                            f"{steps} velocity and {len(gripper)} gripper commands (expected T+1, T+1, T, T)")
    if wrist and len(wrist) != steps + 1:
        raise bags.BagError(f"bag {bag} is inconsistent: {len(wrist)} wrist images for {steps} steps (expected T+1)")
    return Episode(np.stack(frames), np.stack([p for p, _v in joints]), np.stack(velocities).reshape(steps, 7),
                   np.asarray(gripper), description, _measured(joints), str(bag),
                   np.stack(wrist) if wrist else None)


def _by_time(streams: dict, bag) -> Episode:
    """A real-time robot's bag: streams at their own rates, aligned by the time they were logged. Each
    velocity command is a step; its observation is the latest image and joint state logged before it,
    its gripper command the latest one before it (open before the first), its wrist frame (where there
    are any) the latest one before it."""
    images, joints, commands, grips, wrist = (streams[t] for t in STREAMS)
    if not images or not joints or not commands:
        raise bags.BagError(f"bag {bag} holds {len(images)} images, {len(joints)} joint states and "
                            f"{len(commands)} velocity commands: it needs all three")
    image_times, joint_times = np.array([t for t, _ in images]), np.array([t for t, _ in joints])
    grip_times = np.array([t for t, _ in grips])
    wrist_times = np.array([t for t, _ in wrist])
    usable = [(t, v) for t, v in commands
              if t >= image_times[0] and t >= joint_times[0] and (not wrist or t >= wrist_times[0])]
    if not usable:
        raise bags.BagError(f"bag {bag}: every velocity command comes before the first image or joint state")
    latest = lambda times, t: int(np.searchsorted(times, t, side="right")) - 1  # noqa: E731
    frames = [images[latest(image_times, t)][1] for t, _ in usable] + [images[-1][1]]
    states = [joints[latest(joint_times, t)][1] for t, _ in usable] + [joints[-1][1]]
    gripper = [grips[k][1] if (k := latest(grip_times, t)) >= 0 else GRIPPER_AT_START for t, _ in usable]
    wrist_frames = [wrist[latest(wrist_times, t)][1] for t, _ in usable] + [wrist[-1][1]] if wrist else None
    return Episode(np.stack(frames), np.stack([p for p, _v in states]), np.stack([v for _, v in usable]),
                   np.asarray(gripper), {"aligned": "by time", "steps": len(usable)}, _measured(states), str(bag),
                   np.stack(wrist_frames) if wrist else None)


def _measured(joint_states: list) -> np.ndarray | None:
    """The measured velocities of (position, velocity) joint states, where every one holds them."""
    if any(v is None for _p, v in joint_states):
        return None
    return np.stack([v for _p, v in joint_states])


def decode_bag(bag: Path, topics: BagTopics = BagTopics()) -> Episode:
    """Decode one rosbag2 bag (MCAP or sqlite3): ours, stepped in lockstep, by step; any other (a
    stock `ros2 bag record` of a real-time robot) by time. A process decodes each bag once (cached
    while its metadata is unchanged)."""
    bag = Path(bag).resolve()
    if not (bag / "metadata.yaml").is_file():
        raise bags.BagError(f"bag {bag} has no metadata.yaml (not a rosbag2 bag, or half-written)")
    changed = max(f.stat().st_mtime_ns for f in bag.iterdir() if f.is_file())
    return _decode_cached(str(bag), changed, topics)


@dataclass(frozen=True)
class Samples:
    images: torch.Tensor    # (N, 3 × views, S, S) uint8
    states: torch.Tensor    # (N, 8) float32
    actions: torch.Tensor   # (N, 8) float32

    def __len__(self) -> int:
        return len(self.actions)


def samples_from(episodes: list[Episode], image_size: int, labels: str = "commanded",
                 views: tuple[str, ...] = ("front",)) -> Samples:
    """Each step's frames of the cameras `views` (Episode.frames), state and action label."""
    if not episodes:
        return Samples(torch.zeros(0, 3 * len(views), image_size, image_size, dtype=torch.uint8), torch.zeros(0, 8),
                       torch.zeros(0, 8))
    return Samples(
        images=torch.cat([prepare_images(e.frames(views)[:e.steps], image_size) for e in episodes]),
        states=torch.from_numpy(np.concatenate([e.states() for e in episodes])),
        actions=torch.from_numpy(np.concatenate([e.actions(labels) for e in episodes])),
    )


def load_episodes(directory: Path, limit: int | None = None, topics: BagTopics = BagTopics()) -> list[Episode]:
    """The complete bags of one environment folder, in episode order (the first `limit` of them if
    given), or the one bag `directory` is; half-written bags are reported and skipped."""
    directory = Path(directory)
    if not directory.is_dir():
        raise bags.BagError(f"no demonstration folder {directory} (record demos with demo_recorder)")
    if (directory / "metadata.yaml").is_file():
        return [decode_bag(directory, topics)]
    listing = bags.list_bags(directory)
    for half in listing.half_written:
        warnings.warn(f"skipping half-written bag {half}", stacklevel=2)
    if not listing.complete:
        raise bags.BagError(f"{directory} holds no complete demonstration bag")
    if limit is not None and len(listing.complete) < limit:
        raise bags.BagError(f"{directory} holds {len(listing.complete)} complete demonstration bag(s), "
                            f"{limit} wanted")
    return [decode_bag(b, topics) for b in listing.complete[:limit]]


@dataclass(frozen=True)
class ClientData:
    train: Samples
    validation: Samples
    train_episodes: int
    validation_episodes: int
    environment: dict = field(default_factory=dict)  # the training episodes' FLAME description ({}: stock bags)
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))  # (N, 8) of the training frames
    frame_size: int = 0  # the side of the bags' frames, in pixels, before resampling


def split_episodes(episodes: list[Episode], validation_fraction: float, seed: int) -> tuple[list, list]:
    """Split by episode (frames of one episode are near-duplicates; splitting frames would leak)."""
    if not 0.0 <= validation_fraction < 1.0:
        raise ValueError(f"validation fraction must lie in [0, 1), got {validation_fraction}")
    held_out = 0 if len(episodes) < 2 or validation_fraction == 0 else \
        min(len(episodes) - 1, max(1, round(len(episodes) * validation_fraction)))
    order = np.random.default_rng(seed).permutation(len(episodes))
    return [episodes[i] for i in sorted(order[held_out:])], [episodes[i] for i in sorted(order[:held_out])]


def load_client_data(directory: Path, image_size: int, train_fraction: float = 0.9, seed: int = 0,
                     demos: int | None = None, topics: BagTopics = BagTopics(),
                     labels: str = "commanded", views: tuple[str, ...] = ("front",)) -> ClientData:
    train, validation = split_episodes(load_episodes(directory, demos, topics), 1.0 - train_fraction, seed)
    return ClientData(samples_from(train, image_size, labels, views),
                      samples_from(validation, image_size, labels, views),
                      len(train), len(validation), environment=train[0].description if train else {},
                      poses=np.concatenate([e.poses() for e in train]) if train else np.zeros((0, 8)),
                      frame_size=train[0].images.shape[1] if train else 0)
