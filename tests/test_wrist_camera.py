"""The wrist camera (beyond the paper): rendered by the sim, published by the sim node, recorded into the
bags and read by a policy of two views (test_learning rolls that policy out in process and through ROS 2, and
test_policy_node drives a robot with it)."""

import math
import shutil

import numpy as np
import pytest
import torch
from rosbags.rosbag2 import Reader

from flame_bringup.processes import resolve_executable, ros_params
from flame_learning import bags
from flame_learning.checkpoints import policy_config_of
from flame_learning.dataset import decode_bag, load_client_data
from flame_learning.policy import FRONT_AND_WRIST, make_policy
from flame_learning.training import TrainConfig, train
from flame_sim import panda
from flame_sim.envs import make_env
from flame_sim.expert import WaypointExpert
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

TASK = "slide_block_to_target"
ENV = 3
VIEWS = ("front", "wrist")


def _sim_node(fleet, namespace, env_id, **params):
    return fleet.start(f"sim{namespace.replace('/', '_')}", [
        str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r", f"__ns:={namespace}",
        *ros_params(task=TASK, env_id=env_id, **params)])


def _recorder(fleet, namespace, root, demos, env_id=ENV, **params):
    return fleet.start(f"recorder{namespace.replace('/', '_')}", [
        str(resolve_executable("flame_client", "demo_recorder")), "--ros-args", "-r", f"__ns:={namespace}",
        *ros_params(task=TASK, env_ids=[env_id], demos=demos, bag_root=str(root), **params)])


@pytest.fixture(scope="module")
def wrist_bags(tmp_path_factory):
    """Two demonstrations of env 3 recorded with the wrist camera, by a sim node and a recorder in /wrist_3."""
    from fleet import Fleet

    root = tmp_path_factory.mktemp("wrist_bags")
    fleet = Fleet(root.parent / "wrist_logs")
    try:
        _sim_node(fleet, "/wrist_3", ENV, wrist_camera=True)
        recorder = _recorder(fleet, "/wrist_3", root, 2, wrist_camera=True)
        assert recorder.wait(120) == 0, recorder.log
    finally:
        fleet.close()
    return root


def test_the_wrist_camera_moves_nothing_and_changes_no_front_frame():
    spec = make_env(TASK, ENV)
    plain, wrist = (FlameSim(make_task(TASK), spec.factors, wrist_camera=on) for on in (False, True))
    try:
        first_plain, first_wrist = plain.reset(5), wrist.reset(5)
        assert first_plain.wrist_image is None and first_wrist.wrist_image.shape == (128, 128, 3)
        expert = WaypointExpert(plain, plain.task.expert_waypoints(plain))
        for _ in range(30):
            command = expert.act()
            plain.step(*command)
            wrist.step(*command)
            a, b = plain.observation(), wrist.observation()
            np.testing.assert_array_equal(a.joint_positions, b.joint_positions)
            np.testing.assert_array_equal(a.image, b.image)
        # A view of its own, which follows the hand: not the front frame, and not the first one.
        assert np.abs(b.wrist_image.astype(int) - b.image.astype(int)).mean() > 10
        assert np.abs(b.wrist_image.astype(int) - first_wrist.wrist_image.astype(int)).mean() > 1
        np.testing.assert_array_equal(plain.render("wrist"), b.wrist_image)  # any sim renders it on request
    finally:
        plain.close()
        wrist.close()


def test_a_wrist_recording_holds_both_cameras_frame_for_frame(wrist_bags):
    listing = bags.list_bags(bags.env_dir(wrist_bags, TASK, ENV))
    assert len(listing.complete) == 2
    bag = listing.complete[0]
    description = bags.read_description(bag)
    assert description[bags.CAMERAS_KEY] == list(VIEWS)
    steps = description["steps"]
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts["/wrist_3/camera/wrist/image_raw"] == counts["/wrist_3/camera/wrist/camera_info"] == steps + 1
    assert counts["/wrist_3/camera/front/image_raw"] == steps + 1
    with Reader(bag) as reader:
        info = next(bags.TYPESTORE.deserialize_cdr(raw, c.msgtype) for c, _t, raw in reader.messages()
                    if c.topic.endswith("camera/wrist/camera_info"))
    focal = 128 / (2 * math.tan(math.radians(panda.WRIST_CAMERA_FOVY) / 2))  # its own field of view, not the front's
    assert info.header.frame_id == "wrist_camera" and info.k[0] == pytest.approx(focal) and info.width == 128
    episode = decode_bag(bag)
    assert episode.wrist_images.shape == (steps + 1, 128, 128, 3)
    # The frames the robot published are the sim's own wrist view of that episode.
    sim = FlameSim(make_task(TASK), make_env(TASK, ENV).factors, wrist_camera=True)
    first = sim.reset(description["episode_seed"])
    sim.close()
    np.testing.assert_array_equal(episode.wrist_images[0], first.wrist_image)
    np.testing.assert_array_equal(episode.images[0], first.image)
    stacked = episode.frames(VIEWS)
    assert stacked.shape == (steps + 1, 128, 128, 6)
    np.testing.assert_array_equal(stacked[..., 3:], episode.wrist_images)
    data = load_client_data(bag.parent, 32, train_fraction=1.0, views=VIEWS)
    assert data.train.images.shape == (sum(decode_bag(b).steps for b in listing.complete), 6, 32, 32)


def test_a_front_only_bag_cannot_feed_a_wrist_policy_and_folders_do_not_mix(wrist_bags, demo_bags, tmp_path, fleet):
    front_dir = demo_bags.env_dir(TASK, 0, demos=2)
    with pytest.raises(bags.BagError, match="holds no wrist camera frames"):
        load_client_data(front_dir, 32, views=VIEWS)
    for bag in bags.list_bags(front_dir).complete:
        shutil.copytree(bag, bags.env_dir(tmp_path, TASK, 0) / bag.name)
    _sim_node(fleet, "/mixed_0", 0, wrist_camera=True)
    recorder = _recorder(fleet, "/mixed_0", tmp_path, 3, env_id=0, wrist_camera=True)
    assert recorder.wait(120) == 1, recorder.log
    assert "hold the camera(s) front" in recorder.log and "not front, wrist" in recorder.log
    assert len(bags.list_bags(bags.env_dir(tmp_path, TASK, 0)).complete) == 2  # nothing added
    assert bags.camera_root(tmp_path, VIEWS) == tmp_path / "cameras-front_wrist"
    assert bags.camera_root(tmp_path, ("front",)) == tmp_path


def test_a_two_view_policy_trains_and_is_told_from_its_weights(wrist_bags):
    data = load_client_data(bags.env_dir(wrist_bags, TASK, ENV), 32, train_fraction=1.0, views=VIEWS)
    model = make_policy(32, cameras=FRONT_AND_WRIST)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    losses = train(model, data.train, TrainConfig(local_epochs=1, batch_size=16))
    assert np.isfinite(losses.behaviour)
    assert not torch.equal(before["wrist_encoder.0.weight"], model.state_dict()["wrist_encoder.0.weight"])
    assert policy_config_of(model.state_dict()).cameras == FRONT_AND_WRIST
    assert policy_config_of(make_policy(32).state_dict()).cameras == "front"
    with pytest.raises(ValueError, match="images of 3 channels for a policy of the camera"):
        model(torch.zeros(1, 3, 32, 32), torch.zeros(1, 8))
