"""Expert demonstrations recorded over ROS 2 into rosbag2 MCAP bags, and the dataset read from them."""

import dataclasses
import json
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader

from flame_bringup.processes import resolve_executable, ros_params
from flame_learning import bags
from flame_learning.dataset import decode_bag, load_client_data, load_episodes, split_episodes
from flame_learning.normalization import action_to_command, normalize_action, normalize_state
from flame_sim.envs import demo_seed, make_env
from flame_sim.expert import WaypointExpert
from flame_sim.factors import Factors
from flame_sim.scene import scene_digest
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

TASK = "slide_block_to_target"


def start_robot(fleet, namespace, env_id, bag_root, demos, name="robot", **recorder_params):
    sim = fleet.start(f"{name}_sim", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r",
                                      f"__ns:={namespace}", *ros_params(task=TASK, env_id=env_id)])
    recorder = fleet.start(f"{name}_recorder", [
        str(resolve_executable("flame_client", "demo_recorder")), "--ros-args", "-r", f"__ns:={namespace}",
        *ros_params(task=TASK, env_ids=[env_id], demos=demos, bag_root=str(bag_root), **recorder_params)])
    return sim, recorder


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two demonstrations of env 3, recorded by a sim node and a demo recorder in /robot_3."""
    from fleet import Fleet

    root = tmp_path_factory.mktemp("bags")
    fleet = Fleet(root.parent / "recording_logs")
    try:
        _sim, recorder = start_robot(fleet, "/robot_3", 3, root, demos=2)
        assert recorder.wait(120) == 0, recorder.log
        log = recorder.log
    finally:
        fleet.close()
    return root, log


def test_a_recorded_episode_is_a_rosbag2_mcap_bag_with_the_environment_in_its_metadata(recorded):
    root, log = recorded
    assert "demonstration 2/2 recorded" in log
    directory = bags.env_dir(root, TASK, 3)
    listing = bags.list_bags(directory)
    assert [p.name for p in listing.complete] == ["episode_000", "episode_001"] and not listing.half_written
    assert not (directory / bags.PARTIAL_DIR).exists()
    spec = make_env(TASK, 3)
    for bag in listing.complete:
        description = bags.read_description(bag)
        assert Factors.from_json(description["factors"]) == spec.factors
        assert (description["env_id"], description["seed"], description["split"]) == (3, spec.seed, "train")
        assert description["episode_seed"] == demo_seed(spec.seed, description["attempt"])
        assert description["scene"] == scene_digest(make_task(TASK), spec.factors)
        assert description["success"] is True and description["steps"] > 10
        with Reader(bag) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        steps = description["steps"]
        assert counts == {"/robot_3/camera/front/image_raw": steps + 1, "/robot_3/camera/front/camera_info": steps + 1,
                          "/robot_3/joint_states": steps + 1, "/robot_3/task_success": steps + 1,
                          "/robot_3/forward_velocity_controller/commands": steps, "/robot_3/gripper/command": steps}


def test_bags_open_with_the_independent_mcap_library(recorded):
    root, _ = recorded
    bag = bags.list_bags(bags.env_dir(root, TASK, 3)).complete[0]
    topics, last_success = {}, None
    with Reader(bag) as rosbags_reader:
        expected = sum(c.msgcount for c in rosbags_reader.connections)
    with open(next(bag.glob("*.mcap")), "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary().statistics.message_count == expected
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            topics[channel.topic] = schema.name
            if channel.topic.endswith("camera/front/image_raw"):
                assert (decoded.height, decoded.width, decoded.encoding) == (128, 128, "rgb8")
            if channel.topic.endswith("task_success"):
                last_success = decoded.data
    assert topics["/robot_3/joint_states"] == "sensor_msgs/msg/JointState"
    assert topics["/robot_3/forward_velocity_controller/commands"] == "std_msgs/msg/Float64MultiArray"
    assert last_success is True


def test_a_demonstration_is_the_experts_episode_in_that_environment_and_seed(recorded):
    """Recorded through ROS 2 = the expert run in-process on the same environment and seed."""
    root, _ = recorded
    bag = bags.list_bags(bags.env_dir(root, TASK, 3)).complete[1]
    episode = decode_bag(bag)
    spec = make_env(TASK, 3)
    sim = FlameSim(make_task(TASK), spec.factors)
    sim.reset(episode.description["episode_seed"])
    expert = WaypointExpert(sim, sim.task.expert_waypoints(sim))
    velocities, grippers, positions = [], [], [sim.arm_positions()]
    while not sim.success():
        velocity, gripper = expert.act()
        sim.step(velocity, gripper)
        velocities.append(velocity)
        grippers.append(gripper)
        positions.append(sim.arm_positions())
    first_image = sim.reset(episode.description["episode_seed"]).image
    sim.close()
    assert episode.steps == len(velocities)
    np.testing.assert_allclose(episode.velocities, np.array(velocities), atol=1e-12)
    np.testing.assert_array_equal(episode.gripper, grippers)
    np.testing.assert_allclose(episode.arm_positions, np.array(positions), atol=1e-9)
    np.testing.assert_array_equal(episode.images[0], first_image)
    # Samples pair the state before each command with that command; the gripper starts open.
    np.testing.assert_allclose(episode.actions(), normalize_action(np.array(velocities), np.array(grippers)))
    states = episode.states()
    assert states.shape == (episode.steps, 8) and states[0, 7] == 1.0
    np.testing.assert_allclose(states[1:, 7], 2 * np.array(grippers[:-1]) - 1)
    np.testing.assert_allclose(states[:, :7], normalize_state(np.array(positions[:-1]), np.ones(episode.steps))[:, :7])
    assert np.abs(episode.actions()).max() <= 1.0 and np.abs(states).max() <= 1.0


def test_elsa_labels_are_the_measured_joint_velocities_and_the_next_gripper_state(recorded):
    """ELSA's dataset_loader: action_t = (obs_t.joint_velocities, obs_{t+1}.gripper_open), raw; at rollout
    the joints clamped to ±1 rad/s and the gripper open where (p + 1) / 2 > 0.5."""
    root, _ = recorded
    episode = decode_bag(bags.list_bags(bags.env_dir(root, TASK, 3)).complete[1])
    sim = FlameSim(make_task(TASK), make_env(TASK, 3).factors)
    sim.reset(episode.description["episode_seed"])
    expert = WaypointExpert(sim, sim.task.expert_waypoints(sim))
    measured, next_gripper_open = [], []
    while not sim.success():
        measured.append(sim.observation().joint_velocities[:7])
        velocity, gripper = expert.act()
        sim.step(velocity, gripper)
        next_gripper_open.append(sim.observation().joint_positions[7] > 0.035)  # the fingers apart: open
    sim.close()
    labels = episode.actions("elsa")
    assert labels.shape == (episode.steps, 8) and labels.dtype == np.float32
    np.testing.assert_allclose(labels[:, :7], np.array(measured), atol=1e-6)
    assert np.abs(labels[:, :7]).max() > 0.1  # rad/s, not scaled
    assert set(np.unique(labels[:, 7])) <= {0.0, 1.0}  # 0/1, not ±1
    # The gripper label is the command sent, which is the state the next observation holds.
    np.testing.assert_array_equal(labels[:, 7], episode.gripper)
    agree = np.mean(labels[:, 7].astype(bool) == np.array(next_gripper_open))
    assert agree > 0.9, agree  # the fingers take a few steps to follow a command
    assert not np.allclose(labels, episode.actions("commanded"))
    velocity, gripper = action_to_command(np.array([1.5, -2.0, 0.3, 0, 0, 0, 0, 0.1]), "elsa")
    np.testing.assert_allclose(velocity, [1.0, -1.0, 0.3, 0, 0, 0, 0])
    assert gripper == 1.0
    assert action_to_command(np.array([0.0] * 8), "elsa")[1] == 0.0  # (0 + 1) / 2 is not > 0.5
    with pytest.raises(ValueError, match="labels must be one of commanded, elsa, got 'measured'"):
        episode.actions("measured")


def test_client_data_splits_by_episode_and_resamples_images(recorded):
    root, _ = recorded
    data = load_client_data(bags.env_dir(root, TASK, 3), image_size=32, train_fraction=0.9)
    episodes = load_episodes(bags.env_dir(root, TASK, 3))
    assert (data.train_episodes, data.validation_episodes) == (1, 1)
    assert len(data.train) + len(data.validation) == sum(e.steps for e in episodes)
    assert data.train.images.shape[1:] == (3, 32, 32) and data.train.images.dtype.is_floating_point is False
    assert data.train.states.shape == (len(data.train), 8) and data.train.actions.shape == (len(data.train), 8)
    # An ablation over demonstrations per robot uses the first ones of a larger recording.
    first = load_client_data(bags.env_dir(root, TASK, 3), image_size=32, demos=1)
    assert (first.train_episodes, first.validation_episodes, len(first.train)) == (1, 0, episodes[0].steps)
    with pytest.raises(bags.BagError, match="holds 2 complete demonstration bag"):
        load_episodes(bags.env_dir(root, TASK, 3), limit=5)


def test_split_keeps_a_validation_episode_and_refuses_bad_fractions():
    items = list(range(10))
    train, validation = split_episodes(items, 0.1, seed=0)
    assert (len(train), len(validation)) == (9, 1) and sorted(train + validation) == items
    assert split_episodes(items, 0.1, seed=0) == (train, validation)  # seeded
    assert split_episodes([7], 0.1, seed=0) == ([7], [])
    with pytest.raises(ValueError, match="validation fraction must lie in"):
        split_episodes(items, 1.0, seed=0)


def test_a_damaged_bag_is_refused_with_its_name(recorded, tmp_path):
    root, _ = recorded
    source = bags.list_bags(bags.env_dir(root, TASK, 3)).complete[0]
    damaged = tmp_path / "env_3" / "episode_000"
    shutil.copytree(source, damaged)
    mcap = next(damaged.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(bags.BagError, match="episode_000"):
        decode_bag(damaged)
    (damaged / "metadata.yaml").unlink()
    with pytest.raises(bags.BagError, match="holds no complete demonstration bag"):
        load_episodes(damaged.parent)
    with pytest.raises(bags.BagError, match="no demonstration folder"):
        load_episodes(tmp_path / "nowhere")


def _with_scene(bag: Path, scene: str | None) -> None:
    """Rewrite the scene fingerprint a bag's FLAME description holds (None: drop it, as older recordings)."""
    path = bag / "metadata.yaml"
    metadata = yaml.safe_load(path.read_text())
    custom = metadata["rosbag2_bagfile_information"]["custom_data"]
    description = json.loads(custom[bags.METADATA_KEY])
    description.pop("scene", None)
    if scene is not None:
        description["scene"] = scene
    custom[bags.METADATA_KEY] = json.dumps(description)
    path.write_text(yaml.safe_dump(metadata))


def test_the_scene_fingerprint_follows_the_scene_not_the_machine():
    spec = make_env(TASK, 3)
    digest = scene_digest(make_task(TASK), spec.factors)
    assert digest == scene_digest(make_task(TASK), make_env(TASK, 3).factors)
    moved = dataclasses.replace(spec.factors, camera_offset=(0.01, 0.0, 0.0))
    assert scene_digest(make_task(TASK), moved) != digest
    assert scene_digest(make_task("close_box"), spec.factors) != digest


def test_demonstrations_of_another_scene_are_refused_not_mixed_in(recorded, tmp_path, fleet):
    root, _ = recorded
    for bag in bags.list_bags(bags.env_dir(root, TASK, 3)).complete:
        shutil.copytree(bag, bags.env_dir(tmp_path, TASK, 3) / bag.name)
    first = bags.list_bags(bags.env_dir(tmp_path, TASK, 3)).complete[0]
    _with_scene(first, None)  # recorded before the camera was moved, say
    _sim, recorder = start_robot(fleet, "/stale_3", 3, tmp_path, demos=3)
    assert recorder.wait(120) == 1, recorder.log
    assert "1 demonstration(s) in" in recorder.log and "show another scene" in recorder.log
    assert "episode_000: recorded before scenes were fingerprinted" in recorder.log
    assert len(bags.list_bags(bags.env_dir(tmp_path, TASK, 3)).complete) == 2  # nothing recorded beside them
    # The benchmark, which reuses a complete folder without starting a recorder, refuses it too.
    from flame_bringup.benchmark import record_demos
    from flame_bringup.presets import PRESETS

    preset = PRESETS["smoke"].with_overrides(task=TASK, clients=4)
    _with_scene(first, "0123456789abcdef")
    with pytest.raises(RuntimeError, match="episode_000: 0123456789abcdef, now"):
        record_demos(preset, tmp_path, tmp_path / "logs", env={})


def test_a_killed_recorder_leaves_a_bag_that_is_detected_and_not_trained_on(fleet, tmp_path):
    directory = bags.env_dir(tmp_path, TASK, 5)
    _sim, recorder = start_robot(fleet, "/robot_5", 5, tmp_path, demos=30)
    recorder.wait_for_log("demonstration 1/30 recorded", timeout=90)
    partial = directory / bags.PARTIAL_DIR
    deadline = time.monotonic() + 30
    while not (partial.is_dir() and any(partial.iterdir())):
        assert time.monotonic() < deadline, "no bag in progress to kill the recorder on"
        time.sleep(0.01)
    recorder.kill(signal.SIGKILL)
    recorder.wait(10)
    listing = bags.list_bags(directory)
    assert listing.half_written and all(bags.PARTIAL_DIR in str(p) for p in listing.half_written)
    with pytest.raises(bags.BagError):
        decode_bag(listing.half_written[0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        episodes = load_episodes(directory)
    assert len(episodes) == len(listing.complete) >= 1
    assert any("skipping half-written bag" in str(w.message) for w in caught)


def test_failed_expert_episodes_are_not_kept(fleet, tmp_path):
    """Capped at 5 steps no episode can succeed: nothing is kept and the recorder says why."""
    _sim, recorder = start_robot(fleet, "/robot_6", 6, tmp_path, demos=1, max_steps=5, max_attempts=2)
    assert recorder.wait(90) == 1
    assert "the expert failed after 5 steps; episode not kept" in recorder.log
    assert "2 failed expert episodes, only 0 of 1 demonstrations recorded" in recorder.log
    directory = bags.env_dir(tmp_path, TASK, 6)
    assert bags.list_bags(directory) == bags.BagListing([], [])


def test_a_rosbags_convert_copy_of_a_demonstration_trains_as_the_original(recorded, tmp_path):
    """Our MCAP bag converted to sqlite3 by the stock `rosbags-convert`: the same episode."""
    root, _ = recorded
    original = bags.list_bags(bags.env_dir(root, TASK, 3)).complete[0]
    copies = tmp_path / "converted"
    copies.mkdir()
    done = subprocess.run([str(Path(sys.executable).parent / "rosbags-convert"), "--src", str(original), "--dst",
                           str(copies / "rosbag2_copy"), "--dst-storage", "sqlite3"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert list((copies / "rosbag2_copy").glob("*.db3"))
    mine, theirs = decode_bag(original), load_episodes(copies)[0]
    for field in ("images", "arm_positions", "velocities", "gripper"):
        np.testing.assert_array_equal(getattr(mine, field), getattr(theirs, field), err_msg=field)
    assert load_episodes(copies / "rosbag2_copy")[0].steps == mine.steps  # a bag folder itself, too
