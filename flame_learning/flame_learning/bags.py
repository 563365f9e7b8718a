"""Demonstration bags: one rosbag2 bag (MCAP storage, the Jazzy default) per expert episode.

    bags/<task>/env_<id>/episode_<k>/{metadata.yaml, episode_<k>.mcap}

A bag is written under `env_<id>/.partial/` and moved into place only once the episode has
ended in success and the writer has closed it, so a bag in `env_<id>/` is always complete;
whatever a killed recorder leaves behind stays in `.partial/` and is reported, never read.
The environment's factors and seeds go into the bag's `custom_data` (metadata.yaml).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from flame_transport import robot_contract as contract

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
PARTIAL_DIR = ".partial"
METADATA_KEY = "flame"  # custom_data key holding the episode's JSON description

# Every bag holds the robot's state and the commands it was sent, under their full graph names.
RECORDED_TOPICS = contract.STATE_TOPICS + contract.COMMAND_TOPICS
CAMERAS_KEY = "cameras"  # the description's list of the cameras recorded; absent: the front one alone


def recorded_topics(wrist_camera: bool = False) -> tuple[contract.Topic, ...]:
    return contract.state_topics(wrist_camera) + contract.COMMAND_TOPICS


class BagError(ValueError):
    """A bag or bag folder that cannot be used, with the reason."""


def env_dir(root: Path, task: str, env_id: int) -> Path:
    return Path(root) / task / f"env_{env_id}"


def episode_name(episode: int) -> str:
    return f"episode_{episode:03d}"


@dataclass(frozen=True)
class BagListing:
    complete: list[Path]
    half_written: list[Path]


def list_bags(directory: Path) -> BagListing:
    """The complete bags of one environment folder, in episode order, and any half-written ones. A
    complete bag is any sub-folder with its metadata.yaml (our episode_<k>, or a stock bag's
    rosbag2_<date>); an episode_<k> without one is half-written."""
    directory = Path(directory)
    complete = sorted(p for p in directory.iterdir() if p.is_dir() and p.name != PARTIAL_DIR
                      and (p / "metadata.yaml").is_file()) if directory.is_dir() else []
    half = sorted(p for p in directory.glob("episode_*") if p.is_dir() and not (p / "metadata.yaml").is_file())
    partial = directory / PARTIAL_DIR
    if partial.is_dir():
        half += sorted(p for p in partial.iterdir())
    return BagListing(complete, half)


def camera_root(bag_root: Path, views: tuple[str, ...]) -> Path:
    """Where demonstrations with the cameras `views` live under `bag_root`: the front camera's at the
    root itself (every bag before the wrist camera), others in a folder of their own
    (`<bag_root>/cameras-front_wrist/<task>/env_<id>/`), so neither kind is ever mixed with the other."""
    return Path(bag_root) if tuple(views) == ("front",) else Path(bag_root) / f"cameras-{'_'.join(views)}"


def recorded_cameras(description: dict) -> list[str]:
    """The cameras a bag's description says it holds (bags from before the wrist camera: the front one)."""
    return list(description.get(CAMERAS_KEY, ["front"]))


def refuse_other_cameras(directory: Path, cameras: list[str]) -> None:
    """An environment's demonstrations all hold the same cameras, so a policy that sees the wrist finds it
    in every one: a folder recorded with other cameras is named, not added to."""
    other = [(bag, seen) for bag in list_bags(directory).complete
             if (seen := recorded_cameras(read_description(bag))) != cameras]
    if other:
        bag, seen = other[0]
        raise BagError(f"{len(other)} demonstration(s) in {directory} hold the camera(s) {', '.join(seen)} "
                       f"({bag.name}), not {', '.join(cameras)}; record into another bag folder or remove them")


def refuse_another_scene(directory: Path, scene: str) -> None:
    """Demonstrations are only mixed with ones of the same scene (`flame_sim.scene.scene_digest`):
    a folder recorded before the camera, objects, lights, textures or the expert changed is named, not
    reused."""
    stale = [(bag, old) for bag in list_bags(directory).complete
             if (old := read_description(bag).get("scene")) != scene]
    if stale:
        bag, old = stale[0]
        raise BagError(f"{len(stale)} demonstration(s) in {directory} show another scene than this environment's "
                       f"now ({bag.name}: {old or 'recorded before scenes were fingerprinted'}, now {scene}: the "
                       f"camera, objects, lights, textures or the expert changed since); record into a fresh "
                       f"bag folder or remove them")


def read_description(bag: Path) -> dict:
    """The FLAME description (task, env, seeds, factors, outcome) stored in a bag's metadata."""
    try:
        info = yaml.safe_load((Path(bag) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return json.loads(info["custom_data"][METADATA_KEY])
    except FileNotFoundError:
        raise BagError(f"{bag} has no metadata.yaml (a half-written bag?)") from None
    except (KeyError, TypeError, json.JSONDecodeError, yaml.YAMLError) as err:
        raise BagError(f"{bag}: metadata.yaml holds no FLAME description ({type(err).__name__}: {err})") from None


def canonical_cdr(topic: contract.Topic, serialized: bytes) -> bytes:
    """A message's CDR bytes with the alignment padding zeroed. rclpy leaves padding uninitialised
    (the 4 bytes before a Float64MultiArray's data hold whatever the buffer held), so one message
    serialized in two processes can differ there; a recorder that sends and records these bytes
    records the same demonstration as the same bytes."""
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.deserialize_cdr(serialized, topic.type_name), topic.type_name))


@dataclass(frozen=True)
class RecordedMessage:
    topic: str       # relative to the recording robot's namespace, as the robot contract names it
    log_time: int    # ns
    data: bytes      # the CDR bytes


def recorded_messages(bag: Path) -> list[RecordedMessage]:
    """A FLAME bag's messages in the order the bag gives them (by log time), their topics without the
    namespace the robot was recorded under: the same demonstration recorded by another recorder, in
    another namespace, lists the same."""
    prefix = read_description(bag)["namespace"].rstrip("/") + "/"
    with Reader(bag) as reader:
        return [RecordedMessage(c.topic.removeprefix(prefix), t, bytes(data)) for c, t, data in reader.messages()]


class EpisodeBag:
    """Writes one episode; `commit()` publishes it, `discard()` (or an exception) removes it."""

    def __init__(self, directory: Path, episode: int, description: dict, namespace: str = "",
                 topics: tuple[contract.Topic, ...] = RECORDED_TOPICS):
        """`topics`: the topics the bag records (RECORDED_TOPICS, and `recorded_topics(True)` with the
        wrist camera's)."""
        self.final = Path(directory) / episode_name(episode)
        if self.final.exists():
            raise BagError(f"{self.final} already exists; not overwriting a recorded demonstration")
        self.path = Path(directory) / PARTIAL_DIR / episode_name(episode)
        if self.path.exists():  # left by a recorder that was killed; it was never complete
            shutil.rmtree(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.description = dict(description)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        # Recorded under their full names on the ROS graph, as `ros2 bag record` would.
        prefix = namespace.rstrip("/")
        self._connections = {topic: self._writer.add_connection(f"{prefix}/{topic.name}", topic.type_name,
                                                                typestore=TYPESTORE)
                             for topic in topics}
        self.messages = 0

    def write(self, topic: contract.Topic, stamp_ns: int, serialized: bytes) -> None:
        """`serialized`: the CDR bytes of the message, as they travelled over DDS."""
        self._writer.write(self._connections[topic], stamp_ns, serialized)
        self.messages += 1

    def commit(self, **outcome) -> Path:
        self.description.update(outcome)
        self._writer.set_custom_data(METADATA_KEY, json.dumps(self.description, sort_keys=True))
        self._writer.close()
        self.path.rename(self.final)
        self._cleanup_partial_dir()
        return self.final

    def discard(self) -> None:
        try:
            self._writer.close()
        finally:
            shutil.rmtree(self.path, ignore_errors=True)
            self._cleanup_partial_dir()

    def _cleanup_partial_dir(self) -> None:
        try:
            self.path.parent.rmdir()
        except OSError:
            pass  # other partial bags (another recorder, or a killed one) are still there

